"""gcs-formation: null-space formation control of three quadcopters over MAVLink."""

__version__ = "0.1.0"
