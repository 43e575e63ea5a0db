"""Hostile mission files (issue 10, part 5): however pathological the file, the loader returns a
Mission or raises UserError with one line naming the file; the CLI prints it and exits 2.

Property tests over generated files (mutations of configs/paper.toml's structure and text, random
bytes, TOML-ish token soup) and a regression test for each crash they or a review found.
"""

from __future__ import annotations

import copy
import datetime as dt
import math
import os
import socket
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs_formation.errors import UserError
from gcs_formation.mission import Mission, MissionError, check_flyable, load_mission, loader
from gcs_formation.mission.errors import show_value

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
PAPER_TEXT = PAPER.read_text(encoding="utf-8")
PAPER_DATA = tomllib.loads(PAPER_TEXT)
DEEP = 100_000  # levels: far past the interpreter's recursion limit (1000)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# -- the property ---------------------------------------------------------------------------------
def assert_mission_or_one_line(path: Path) -> Mission | None:
    """load_mission(path) gives a Mission, or a UserError of one line naming the file; nothing
    else (any other exception fails the test with its traceback)."""
    try:
        mission = load_mission(path)
    except UserError as e:
        msg = str(e)
        assert "\n" not in msg and len(msg.splitlines()) == 1, repr(msg)
        assert str(path) in msg, msg
        assert isinstance(e, MissionError)
        return None
    assert isinstance(mission, Mission)
    for t in (0.0, mission.end_s / 2, mission.end_s):  # what a loaded mission is for
        mission.reference(t)
    try:
        check_flyable(mission)
    except MissionError as e:
        assert "\n" not in str(e) and str(path) in str(e)
    return mission


@pytest.fixture(scope="module")
def mission_file(tmp_path_factory) -> Path:
    """One file, rewritten by every example (module-scoped: hypothesis runs many per test)."""
    return tmp_path_factory.mktemp("hostile") / "mission.toml"


# -- a TOML writer for generated documents (inline tables, so any tree is one line per root key) ----
@dataclass(frozen=True)
class Raw:
    """TOML text written as is: values no Python object writes (5000-digit integers, 1e999)."""

    text: str


def toml_string(s: str) -> str:
    out = []
    for c in s:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04X}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def toml_value(v: object) -> str:
    if isinstance(v, Raw):
        return v.text
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, dt.date | dt.time):  # datetime is a date
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_string(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_document(doc: dict) -> str:
    return "".join(f"{toml_string(k)} = {toml_value(v)}\n" for k, v in doc.items())


def test_the_writer_round_trips_the_paper_mission():
    assert tomllib.loads(toml_document(PAPER_DATA)) == PAPER_DATA


# -- generated values and mutations of configs/paper.toml ----------------------------------------
SCHEMA_KEYS = sorted(
    {*loader._ROOT_KEYS, *loader._PHASE_KEYS, *loader._TERM_KEYS, *loader._ORIENTATION_KEYS}
    | {"name", "end_s", "lambda1", "lambda2", "orientation_error", "max_speed_m_s", "x", "y", "z",
       "constant_m", "terms", "d1_m", "d2_m", "beta_deg", "beta_rad", "lat_deg", "lon_deg", "alt_m",
       "takeoff_altitude_m", "min_altitude_m", "max_accel_m_s2", "max_horizontal_m", "max_altitude_m",
       "r1_enu_m", "r2_enu_m", "r3_enu_m"}
)  # fmt: skip
RAW_NUMBERS = [
    Raw("1" + "0" * 5000),  # over Python's 4300-digit int() limit
    Raw("-" + "9" * 4301),
    Raw("0x" + "f" * 5000),  # hex: parsed, but repr() of it raises ValueError
    Raw("1" + "0" * 400),  # float() of it: OverflowError
    Raw("1e999"),
    Raw("-1e999"),
    Raw("+nan"),
    Raw("5e-324"),
    Raw("1.7976931348623157e308"),
]
RAW_VALUES = [
    *RAW_NUMBERS,
    Raw("[" * 40 + "]" * 40),
    Raw("[" * 3000 + "]" * 3000),  # past the interpreter's recursion limit inside tomllib
    Raw("{a = " * 3000 + "1" + "}" * 3000),
    Raw('"' + "x" * 100_000 + '"'),
]
EDGY_NUMBERS = [0, -1, 1, 0.0, -0.0, 1e-300, -1e-300, 1e200, 1e300, 1e308, -1e308, 90, 180, -90,
                86_400, 86_401, 2.5, 1e7, 2**63, -(2**63), 3.0, 15.0, 20.0]  # fmt: skip
keys = st.sampled_from(SCHEMA_KEYS) | st.text(max_size=12)
numbers = st.integers() | st.floats() | st.sampled_from(EDGY_NUMBERS) | st.sampled_from(RAW_NUMBERS)
raws = st.sampled_from(RAW_VALUES)
scalars = st.one_of(
    st.booleans(),
    numbers,
    numbers,
    st.text(max_size=20),
    st.dates(),
    st.datetimes(timezones=st.none() | st.just(dt.UTC)),
    st.times(),
    raws,
    raws,
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=4),
    max_leaves=8,
)


def slots(node: object):
    """(container, key or index) of every value in a parsed TOML tree."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in list(items):
        yield node, k
        yield from slots(v)


@st.composite
def mutated_paper(draw) -> dict:
    """configs/paper.toml with 1-4 of: a value replaced by any TOML value, a key deleted, a key
    added, a value nested in an array, a table or thousands of arrays, an array item repeated."""
    doc = copy.deepcopy(PAPER_DATA)
    for _ in range(draw(st.integers(1, 4))):
        parent, k = draw(st.sampled_from(list(slots(doc))))
        op = draw(
            st.sampled_from(["replace", "replace", "delete", "add", "in_array", "in_table", "deep", "repeat"])
        )
        if op == "replace":
            parent[k] = draw(values)
        elif op == "delete":
            del parent[k]
        elif op == "add" and isinstance(parent, dict):
            parent[draw(keys)] = draw(values)
        elif op == "add":
            parent.insert(k, draw(values))
        elif op == "in_array":
            parent[k] = [parent[k]]
        elif op == "in_table":
            parent[k] = {draw(keys): parent[k]}
        elif op == "deep":
            n = draw(st.sampled_from([2, 33, 3000]))
            parent[k] = Raw("[" * n + toml_value(parent[k]) + "]" * n)
        elif isinstance(parent, list):
            parent.append(copy.deepcopy(parent[k]))
    return doc


@FUZZ
@given(mutated_paper())
def test_any_mutation_of_the_paper_mission_loads_or_gives_one_line(mission_file, doc):
    mission_file.write_text(toml_document(doc), encoding="utf-8")
    assert_mission_or_one_line(mission_file)


@st.composite
def one_number_changed(draw) -> dict:
    """configs/paper.toml with one of its numbers replaced by any number (the rest stays valid, so
    the loader gets as far as that number's checks)."""
    doc = copy.deepcopy(PAPER_DATA)
    numeric = [(p, k) for p, k in slots(doc) if isinstance(p[k], int | float) and not isinstance(p[k], bool)]
    parent, k = draw(st.sampled_from(numeric))
    parent[k] = draw(numbers)
    return doc


@settings(FUZZ, max_examples=200)
@given(one_number_changed())
def test_any_number_of_the_paper_mission_loads_or_gives_one_line(mission_file, doc):
    mission_file.write_text(toml_document(doc), encoding="utf-8")
    assert_mission_or_one_line(mission_file)


# -- mutations of the text, random bytes, token soup -----------------------------------------------
TOKENS = ["[", "]", "[[", "]]", "{", "}", "=", ".", ",", '"', "'", '"""', "'''", "\\", "#", "\n", "\r\n",
          "\r", " ", "\t", "\x00", "\ufeff", "\u2028", "é", "a", "x", "1", "0x", "1.5", "-", "+", "_", "e",
          "inf", "nan", "true", "1979-05-27", "07:32:00", "T", "Z", "[[phases]]", "[mission]", "end_s",
          "start_s", "terms", "phases", "centroid", "= 1", " = [", "{ amplitude_m = 1, omega_rad_s = ",
          "9" * 4400]  # fmt: skip
soup = st.lists(st.sampled_from(TOKENS), max_size=60).map("".join)


@st.composite
def mutated_text(draw) -> bytes:
    """configs/paper.toml's bytes with 1-6 spans deleted, repeated, or replaced by tokens or bytes."""
    data = bytearray(PAPER_TEXT.encode("utf-8"))
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(data)))
        j = min(len(data), i + draw(st.integers(0, 40)))
        op = draw(st.sampled_from(["delete", "repeat", "tokens", "bytes"]))
        if op == "delete":
            new = b""
        elif op == "repeat":
            new = bytes(data[i:j]) * draw(st.integers(2, 50))
        elif op == "tokens":
            new = draw(soup).encode("utf-8")
        else:
            new = draw(st.binary(max_size=20))
        data[i:j] = new
    return bytes(data)


@settings(FUZZ, max_examples=100)
@given(mutated_text())
def test_any_mangling_of_the_paper_text_loads_or_gives_one_line(mission_file, data):
    mission_file.write_bytes(data)
    assert_mission_or_one_line(mission_file)


@settings(FUZZ, max_examples=50)
@given(st.binary(max_size=400) | soup.map(str.encode) | st.text(max_size=200).map(str.encode))
def test_random_bytes_and_toml_ish_text_give_one_line(mission_file, data):
    mission_file.write_bytes(data)
    assert_mission_or_one_line(mission_file)


# -- the depth scan must not see brackets in strings and comments ---------------------------------
tricky = st.text(alphabet="[]{}.=,#'\"\\\n\t ab\u00e9", max_size=30)


@st.composite
def any_string_toml(draw) -> tuple[str, str]:
    """(s, TOML for s) in one of TOML's four string forms that can hold it."""
    s = draw(tricky)
    forms = ["basic"]
    if "'" not in s and "\n" not in s:
        forms.append("literal")
    if "'''" not in s and not s.endswith("''"):
        forms.append("ml-literal")
    forms.append("ml-basic")
    form = draw(st.sampled_from(forms))
    if form == "basic":
        return s, toml_string(s)
    if form == "literal":
        return s, f"'{s}'"
    if form == "ml-literal":
        return s, f"'''\n{s}'''"
    body = "".join("\\" + c if c in '"\\' else "\\t" if c == "\t" else c for c in s)
    return s, f'"""\n{body}"""'


@settings(max_examples=150, deadline=None)
@given(st.lists(any_string_toml(), min_size=1, max_size=6), st.integers(0, 40), tricky)
def test_the_depth_scan_skips_strings_and_comments(strings, depth, comment):
    comment = comment.replace("\n", " ")
    inner = "[" + ", ".join(toml for _, toml in strings) + "]"  # one level
    text = f"# {comment}\nk = {'[' * (depth - 1)}{inner}{']' * (depth - 1)} # {comment}\n" if depth else (
        f"# {comment}\n" + "".join(f"k{i} = {toml}  # {comment}\n" for i, (_, toml) in enumerate(strings))
    )  # fmt: skip
    data = tomllib.loads(text)  # valid TOML, holding exactly these strings
    if depth == 0:
        assert [data[f"k{i}"] for i in range(len(strings))] == [s for s, _ in strings]
    found = loader.nesting_too_deep(text)
    assert (found is not None) == (depth > loader.MAX_NESTING), (found, text)


def test_the_depth_scan_counts_dotted_keys_but_not_dots_in_quoted_keys():
    n = loader.MAX_NESTING
    assert loader.nesting_too_deep("a" + ".a" * (n - 1) + " = 1\n") is None  # n parts
    assert "dotted key" in loader.nesting_too_deep("x = 1.5\na" + ".a" * n + " = 1\n")
    assert "line 2" in loader.nesting_too_deep("x = 1.5\n[" + ".".join(["a"] * (n + 1)) + "]\n")
    assert loader.nesting_too_deep('"' + "a." * 1000 + '" = 1.5\n') is None
    assert loader.nesting_too_deep("a = [" + "1.5, " * 1000 + "]\n") is None
    assert loader.nesting_too_deep(PAPER_TEXT) is None


# -- regressions (what each did before, in its comment) and the other hostile kinds ---------------
def _paper(old: str, new: str) -> str:
    assert PAPER_TEXT.count(old) == 1, old
    return PAPER_TEXT.replace(old, new)


TERM = "{ amplitude_m = 4.0, omega_rad_s = 0.5 }"
REGRESSIONS = [
    # (id, file text, expected key path or None, fragment of the message)
    ("deep-array", "a = " + "[" * DEEP + "]" * DEEP + "\n", None,
     "TOML nested deeper than 32 levels (line 1: arrays, inline tables"),  # RecursionError
    ("deep-inline-table", "a = " + "{b = " * DEEP + "1" + "}" * DEEP + "\n", None,
     "nested deeper than 32 levels"),  # RecursionError
    ("deep-array-in-paper", _paper("lambda1 = 2.5", "lambda1 = " + "[" * 5000 + "]" * 5000), None,
     "line 17: arrays"),  # RecursionError
    ("deep-dotted-key", "a" + ".a" * DEEP + " = 1\n", None,
     "nested deeper than 32 levels (line 1: a dotted key of more than 32 parts)"),  # hung: quadratic
    ("deep-table-header", "[" + ".".join(["a"] * DEEP) + "]\n", None,
     "a dotted key of more than 32 parts"),  # 7-13 s of parsing, then RecursionError in repr
    ("decimal-over-4300-digits", _paper("end_s = 20.0", "end_s = 1" + "0" * 5000), None,
     "line 11: an integer of more than 4300 digits"),  # ValueError
    ("negative-over-4300-digits", _paper("d1_m = 2.0", "d1_m = -" + "9" * 4301), None,
     "an integer of more than 4300 digits"),  # ValueError
    ("hex-of-5000-digits", _paper("d1_m = 2.0", "d1_m = 0x" + "f" * 5000), "phases[0].shape.d1_m",
     "must be a finite number, got 39802768403379665923... (6021 digits)"),  # ValueError from repr
    ("hex-in-unknown-key", _paper("[mission]\n", "[mission]\nbig = 0x" + "f" * 5000 + "\n"),
     "mission.big", "unknown key (value 39802768403379665923... (6021 digits))"),  # ValueError from repr
    ("hex-in-array", _paper("lambda2 = 2.5", "lambda2 = [0x" + "f" * 5000 + "]"), "gains.lambda2",
     "must be an array of 3 numbers, got [39802768403379665923... (6021 digits)]"),  # ValueError
    ("omega-1e300", _paper(TERM, "{ amplitude_m = 4.0, omega_rad_s = 1e300 }"),
     "phases[0].centroid.x.terms[0].amplitude_m", "amplitude_m * omega_rad_s^2 overflows"),  # OverflowError
    ("omega-1e308", _paper(TERM, "{ amplitude_m = 4.0, omega_rad_s = 1e308 }"),
     "phases[0].centroid.x.terms[0].omega_rad_s",
     "omega_rad_s * mission.end_s overflows a float, got 1e+308"),  # ZeroDivisionError
    ("tiny-amplitude-fast", _paper(TERM, "{ amplitude_m = 1e-300, omega_rad_s = 1e200 }"),
     "phases[0].centroid", "too fast to sample"),  # OverflowError (omega**2)
    ("amplitudes-sum-overflows",
     _paper(TERM, "{ amplitude_m = 1e308, omega_rad_s = 0.0 }, { amplitude_m = 1e308, omega_rad_s = 0.0 }"),
     "phases[0].centroid.x.terms", "the sum of the terms' amplitudes"),  # loaded: a reference of inf
    ("formation-overflows", _paper("d1_m = 2.0\nd2_m = 2.0", "d1_m = 1e308\nd2_m = 1e308"), "phases[1]",
     "too large: the formation of d1_m = 1e+308, d2_m = 1e+308 overflows a float"),  # nan; a numpy warning
    ("nul-byte", _paper("[gains]", "[gains]\x00"), None, "not a text file (a NUL byte at offset"),
    ("byte-order-mark", "\ufeff" + PAPER_TEXT, None, "byte order mark (U+FEFF)"),
    ("newline-in-key", _paper("d1_m = 2.0", '"d1\\nm" = 2.0'), 'phases[0].shape."d1\\nm"',
     "unknown key"),  # shown as "d1 m"
    ("line-separator-in-key", _paper("d1_m = 2.0", '"d1\u2028m" = 2.0'), 'phases[0].shape."d1\\u2028m"',
     "unknown key"),  # the raw U+2028 made a second line (str.splitlines)
    ("cr-and-escape-in-key", _paper("[mission]\n", '[mission]\n"\\r\\u001b[2J" = 1\n'),
     'mission."\\r\\u001B[2J"', "unknown key (value 1)"),  # a raw CR and ESC: two lines, a cleared screen
    ("long-key", _paper("[mission]\n", "[mission]\n" + "k" * 500_000 + " = 1\n"),
     'mission."' + "k" * 57 + '..."', "unknown key"),  # a line of 500 000 characters
    ("long-string", _paper("[mission]\n", '[mission]\nnote = "' + "x" * 500_000 + '"\n'),
     "mission.note", "unknown key (value 'xxxxxxxx"),
    ("date-for-number", _paper("d1_m = 2.0", "d1_m = 1979-05-27"), "phases[0].shape.d1_m", "(date)"),
    ("time-for-number", _paper("end_s = 20.0", "end_s = 07:32:00"), "mission.end_s", "(time)"),
    ("datetime-in-vector", _paper("r1_enu_m = [0.0, 0.0, 0.0]", "r1_enu_m = [0.0, 1979-05-27T07:32:00Z, 0]"),
     "initial_positions.r1_enu_m[1]", "(datetime)"),
    ("mixed-array", _paper("lambda2 = 2.5", "lambda2 = [1, 'a', [2], {b = 3}]"), "gains.lambda2",
     "must be an array of 3 numbers"),
    ("table-for-phases", _paper("[[phases]]\nname = \"A\"", "[phases.x]\nname = \"A\""), None,
     "not valid TOML"),
    ("empty-tables", "[mission]\n[gains]\n[[phases]]\n", "mission.end_s", "missing"),
    ("duplicate-table", _paper("[gains]", "[mission]\n[gains]"), None, "not valid TOML: Cannot declare"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("text", "key", "fragment"), [r[1:] for r in REGRESSIONS], ids=[r[0] for r in REGRESSIONS]
)
def test_hostile_file_gives_one_line(tmp_path, text, key, fragment):
    path = tmp_path / "m.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and "\n" not in msg and len(msg) < 400, msg[:500]
    assert msg.startswith(f"{path}: {key + ': ' if key else ''}"), msg
    assert info.value.key == key
    assert fragment in msg, msg


def test_a_mission_just_under_the_size_limit_loads(tmp_path):
    path = tmp_path / "big.toml"
    pad = "#" * 99 + "\n"
    body = PAPER_TEXT.encode("utf-8")
    n = (loader.MAX_FILE_BYTES - len(body)) // len(pad)
    data = body + (pad * n).encode() + b"#" * (loader.MAX_FILE_BYTES - len(body) - n * len(pad))
    assert len(data) == loader.MAX_FILE_BYTES
    path.write_bytes(data)
    assert load_mission(path).name == "paper-section-v"
    path.write_bytes(data + b"\n")
    with pytest.raises(MissionError, match=r"is 1048577 bytes, over the 1048576-byte \(1 MiB\) limit"):
        load_mission(path)


def test_a_1_gib_file_is_refused_unread(tmp_path, monkeypatch):
    path = tmp_path / "huge.toml"
    with path.open("wb") as f:
        f.truncate(1 << 30)  # sparse: no disk, but 1 GiB of NULs to read
    monkeypatch.setattr(loader.os, "open", _must_not_open)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert (
        str(info.value)
        == f"{path}: is 1073741824 bytes, over the 1048576-byte (1 MiB) limit of a mission file"
    )


def _must_not_open(*args, **kwargs):
    raise AssertionError(f"opened {args[0]}")


def test_a_file_that_grows_past_the_limit_while_read_is_refused(tmp_path, monkeypatch):
    path = tmp_path / "growing.toml"
    path.write_text(PAPER_TEXT)
    real_fstat = os.fstat

    def fstat_before_growth(fd):  # the size stat reports, then the file grows before the read
        st = real_fstat(fd)
        with path.open("ab") as f:
            f.write(b"#" * loader.MAX_FILE_BYTES)
        return st

    monkeypatch.setattr(loader.os, "fstat", fstat_before_growth)
    with pytest.raises(MissionError, match="is more than 1048576 bytes, over the"):
        load_mission(path)


@pytest.mark.timeout(10)
def test_a_fifo_is_refused_without_waiting_for_a_writer(tmp_path):
    path = tmp_path / "pipe.toml"
    os.mkfifo(path)
    with pytest.raises(MissionError) as info:
        load_mission(path)  # before: open() blocked until a writer came
    assert str(info.value) == f"{path}: is a FIFO (named pipe), not a mission file"


@pytest.mark.parametrize("device", ["/dev/null", "/dev/zero", "/dev/urandom"])
def test_a_device_is_refused_unopened(device, monkeypatch):
    if not Path(device).exists():
        pytest.skip(f"no {device}")
    monkeypatch.setattr(loader.os, "open", _must_not_open)
    with pytest.raises(MissionError) as info:
        load_mission(device)  # before: /dev/zero and /dev/urandom were read until memory ran out
    assert str(info.value) == f"{device}: is a character device, not a mission file"


def test_a_socket_is_refused(tmp_path):
    path = tmp_path / "s.toml"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.bind(str(path))
        with pytest.raises(MissionError, match="is a socket, not a mission file"):
            load_mission(path)


def test_a_directory_and_a_missing_file(tmp_path):
    with pytest.raises(MissionError, match="is a directory, not a mission file"):
        load_mission(tmp_path)
    with pytest.raises(MissionError, match="mission file not found"):
        load_mission(tmp_path / "nope.toml")
    (tmp_path / "file").write_text("")
    with pytest.raises(MissionError, match="cannot read mission file: Not a directory"):
        load_mission(tmp_path / "file" / "m.toml")


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_an_unreadable_file(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text(PAPER_TEXT)
    path.chmod(0)
    with pytest.raises(MissionError, match="cannot read mission file: Permission denied"):
        load_mission(path)


def test_an_unreadable_file_even_as_root(tmp_path, monkeypatch):
    path = tmp_path / "m.toml"
    path.write_text(PAPER_TEXT)

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(loader.os, "open", denied)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value) == f"{path}: cannot read mission file: Permission denied"


def test_a_name_with_a_nul_character():
    with pytest.raises(MissionError, match="its name holds a NUL character"):
        load_mission("a\0b.toml")  # before: ValueError: embedded null byte


def test_a_file_name_with_a_newline_stays_one_line(tmp_path):
    path = tmp_path / "two\nlines.toml"
    path.write_text(_paper("beta_deg = 90.0", "beta_deg = 190.0"))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and "two\\nlines.toml: phases[0].shape.beta_deg" in msg


def test_recursion_inside_tomllib_is_still_one_line(tmp_path, monkeypatch):
    # The scan stops tomllib's recursion long before the interpreter's limit; if a caller with
    # little stack left still hits it, the file is named all the same.
    path = tmp_path / "m.toml"
    path.write_text("a = [[[1]]]\n")

    def recurse(text):
        raise RecursionError("maximum recursion depth exceeded")

    monkeypatch.setattr(loader.tomllib, "loads", recurse)
    with pytest.raises(MissionError, match="TOML nested too deeply to parse"):
        load_mission(path)


def test_the_check_is_bounded_over_the_whole_mission(tmp_path, monkeypatch):
    # Phases that would each fit MAX_SAMPLES, but together exceed the mission's budget, are judged
    # by the analytic bound (before: 15 000 phases sharing 15 000 terms, a 1 MiB file, took hours).
    monkeypatch.setattr(loader, "MAX_CHECK_WORK", 1_000)
    path = tmp_path / "m.toml"
    path.write_text(_paper("max_horizontal_m = 15.0", "max_horizontal_m = 4.5"))  # reaches 5.0 (bound 5.66)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert "phases[0].centroid: reference leaves the geofence: horizontal distance up to 5.66 m" in str(
        info.value
    ) and "too much to sample in one mission" in str(info.value)
    monkeypatch.setattr(loader, "MAX_CHECK_WORK", 100_000_000)
    with pytest.raises(MissionError, match=r"horizontal distance 5 m at t = 2.64 s"):  # sampled
        load_mission(path)


@pytest.mark.parametrize(
    ("value", "shown"),
    [
        (10**5000, "10000000000000000000... (5001 digits)"),
        (-(10**50), "-10000000000000000000... (51 digits)"),
        (10**39, "1" + "0" * 39),
        ("x" * 10**6, "'" + "x" * 56 + "..."),
        ([[[[[1]]]]], "[[[[...]]]]"),
        ({"a": list(range(100))}, "{'a': [0, 1, 2, 3, 4, 5, 6, 7, ...]}"),
        ("a\u2028b\x1b", "'a\\u2028b\\x1b'"),
        (dt.date(1979, 5, 27), "datetime.date(1979, 5, 27)"),
    ],
    ids=[
        "5001-digits",
        "51-digits",
        "40-digits",
        "megabyte-string",
        "nested",
        "long-array",
        "controls",
        "date",
    ],
)
def test_values_are_shown_short_whatever_they_are(value, shown):
    assert show_value(value) == shown


def test_a_deeply_nested_value_is_shown_without_recursing():
    deep: list = []
    for _ in range(DEEP):
        deep = [deep]
    assert show_value(deep) == "[[[[...]]]]"


# -- the command line ---------------------------------------------------------------------------
@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ["deep", "fifo", "huge-integer"])
def test_fly_with_a_hostile_mission_exits_2_with_one_line(tmp_path, kind):
    path = tmp_path / f"{kind}.toml"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "deep":
        path.write_text("a = " + "[" * DEEP + "]" * DEEP + "\n")
    else:
        path.write_text(_paper("end_s = 20.0", "end_s = " + "7" * 5000))
    vehicles = "udpin:127.0.0.1:0,udpin:127.0.0.1:0,udpin:127.0.0.1:0"
    r = subprocess.run(
        [sys.executable, "-m", "gcs_formation.cli", "fly", "--vehicles", vehicles, "--mission", str(path),
         "--log", str(tmp_path / "log")],
        cwd=ROOT, capture_output=True, text=True, timeout=50,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"gcs-formation: error: {path}: "), lines[0]
    expected = {"deep": "TOML nested deeper than 32 levels", "fifo": "is a FIFO (named pipe)",
                "huge-integer": "an integer of more than 4300 digits"}[kind]  # fmt: skip
    assert expected in lines[0]
    assert not (tmp_path / "log").exists()
