"""The tracking controller is SPEC §5 steps 1-6 exactly (limits off), and the plant integrates
the vectors' sequences; checked against the independent vectors of /work/shared/vectors/quadrotor.json.

Both 'controller' sequences are embedded (the shared file's are used instead when present). Each
block: s (12), pd_now (3), pd_next (3), psid_now, psid_next, w (4), phi_ref, theta_ref. Trial 1
starts 5 cm off and asks for 18000 rad/s^2: the literal controller is dead-beat (SPEC §5).

Tolerances: the vectors print states to 12 decimals, and tau~ = dr/To is a difference of angle
references divided by To twice, so a 1e-9 rad reference rounding shows as ~2e-5 rad/s^2 in w.
"""

import dataclasses
import json
import math
from pathlib import Path

import pytest

from sitl.quadrotor import Quadrotor, QuadrotorParams, derivative
from sitl.tracking import TrackingController, TrackingGains

SHARED = Path(__file__).parent / "vectors" / "quadrotor.json"  # copy of /work/shared/vectors

EMBEDDED = """
    0.0 2.0 0.0 -0.0 2.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0 2.0 0.019999916667 -1.2499993e-05 2.0
    0.0 0.0 9.81 -127.4140372268 0.8494033105 0.0 -0.012741403723 8.4940331e-05

    0.019999996528 1.999998611226 -5.20804e-07 -0.000208321347 1.999999999336 -3.98174e-07
    -0.006370701861 -1.274140372268 4.2470166e-05 0.008494033105 0.0 0.0 0.019999916667
    -1.2499993e-05 2.0 0.039999333337 -4.9999896e-05 2.0 0.0 0.0 9.8114872306 -26.9712318084
    3.5762728599 0.0 -0.026905790254 0.000519013915

    0.039999933295 1.999984429223 -7.922983e-06 -0.001502498856 2.000000038273 5.124895e-06
    -0.020460667174 -1.543852690352 0.00030622414 0.044256761704 0.0 0.0 0.039999333337
    -4.9999896e-05 2.0 0.059997750025 -0.000112499473 2.0 0.0 0.0 9.813653181 123.3106881066
    1.5962646255 0.0 -0.028724223731 0.00107865004

    0.059999548415 1.999930050562 -3.5007332e-05 -0.004065990083 2.000000122376 7.791348e-06
    -0.029733659673 -0.310745809286 0.000828604988 0.06021940796 0.0 0.0 0.059997750025
    -0.000112499473 2.0 0.079994666773 -0.000199998333 2.0 0.0 0.0 9.8140044865 31.1987499981
    0.2605710615 0.0 -0.028913694012 0.001656892215

    0.07999834276 1.999818755372 -9.0635914e-05 -0.007085026345 2.000000171837 1.313476e-06
    -0.031281180266 0.001241690695 0.001443827621 0.062825118575 0.0 0.0 0.079994666773
    -0.000199998333 2.0 0.099989583659 -0.000312495931 2.0 0.0 0.0 9.8139016015 9.9068551847
    -0.1236944972 0.0 -0.028384088838 0.002230161032

    0.09999571958 1.999646433986 -0.000176790653 -0.010137619918 2.000000140647 -7.311207e-06
    -0.030773420599 0.100310242542 0.002065894081 0.061588173602 0.0 0.0 0.099989583659
    -0.000312495931 2.0 0.11998200081 -0.000449991563 2.0 0.0 0.0 9.8138460737 1.1028668333
    -0.219329014 0.0 -0.027748566081 0.002791256477

    0.119991070364 1.999413828443 -0.000293096209 -0.013106189287 2.000000031389 -1.404042e-05
    -0.029715174832 0.111338910875 0.002670809367 0.059394883463 0.0 0.0 0.11998200081
    -0.000449991563 2.0 0.139971418417 -0.000612484369 2.0 0.0 0.0 9.8138185239 -1.644978663
    -0.2085770703 0.0 -0.027192996589 0.003340258182

    0.139983801813 1.999122917114 -0.000438561556 -0.015970020859 1.999999868433 -1.8086812e-05
    -0.028684034657 0.094889124245 0.003254329348 0.05730911276 0.0 0.0 0.139971418417
    -0.000612484369 2.0 0.159957336747 -0.000799973334 2.0 0.0 0.0 9.813795731 -2.161469594
    -0.1686922398 0.0 -0.026758459919 0.003879294319

---

    0.05 2.0 -0.03 -0.0 2.04 0.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0 0.0 2.0 0.019999916667 -1.2499993e-05
    2.0 0.0 0.01 -2.19 18127.2379046732 10235.0817791043 100.0 1.812723790467 1.02350817791

    0.07000925265 2.003666496493 -0.030015630421 -0.005902881065 2.03940375493 -0.11782434598
    0.906361895234 181.272379046732 0.511754088955 102.350817791042 0.005 1.0 0.019999916667
    -1.2499993e-05 2.0 0.039999333337 -4.9999896e-05 2.0 0.0 0.01 6.5936220236 -33743.1209692875
    -17912.9311022412 -2.5 0.069863104959 0.153372427806

    0.089833437862 1.960067398885 -0.029842219296 0.040258611331 2.037820316217 -0.200191343886
    1.031929637237 -156.158830646143 0.639615711754 -76.77849323137 0.014875 0.975 0.039999333337
    -4.9999896e-05 2.0 0.059997750025 -0.000112499473 2.0 0.0 0.01 5.3052591672 13125.2499895519
    6122.2909009111 -4.9375 0.013213103908 0.095065242373

    0.109323250158 1.941667887596 -0.029307603295 0.061111652914 2.03551808202 -0.25551864975
    0.126603830253 -24.906330750624 0.177945324485 -15.555584222259 0.024378125 0.925625
    0.059997750025 -0.000112499473 2.0 0.079994666773 -0.000199998333 2.0 0.0 0.01 11.7504339846
    1956.4405733509 1088.8201035553 -4.7515625 -0.017528000994 0.064967426928

    0.12866078474 1.927804047413 -0.028661767742 0.065131983471 2.033052834192 -0.237169816001
    -0.024637448586 -5.341925017115 0.076830487441 -4.667383186705 0.033396796875 0.878109375
    0.079994666773 -0.000199998333 2.0 0.099989583659 -0.000312495931 2.0 0.0 0.01 11.8700998738
    442.9277745676 284.5552894436 -4.5093359375 -0.028076363227 0.049121736108

    0.147901079077 1.920895575657 -0.028033396578 0.059923656384 2.030782452504 -0.216894821693
    -0.055910310029 -0.912647271438 0.044384420046 -1.821830292269 0.041952423828 0.833016015625
    0.099989583659 -0.000312495931 2.0 0.11998200081 -0.000449991563 2.0 0.0 0.01 11.6781714605
    144.8538650643 105.108370693 -4.2778134766 -0.028284238795 0.040466807042

    0.167087158865 1.916572509256 -0.027467833276 0.053151883082 2.028705488623 -0.198490650161
    -0.05779408949 0.535891379205 0.031421535658 -0.770746585339 0.050068693311 0.790237880859
    0.11998200081 -0.000449991563 2.0 0.139971418417 -0.000612484369 2.0 0.0 0.01 11.4994139985
    28.8363761645 37.1432713967 -4.0581347412 -0.025943657525 0.034664614052

    0.18623611911 1.913331619708 -0.02696834876 0.04687494139 2.026803913589 -0.181814085389
    -0.05099335689 0.824255140849 0.025571233374 -0.399313871372 0.057768165382 0.749656533447
    0.139971418417 -0.000612484369 2.0 0.159957336747 -0.000799973334 2.0 0.0 0.01 11.3414207641
    -10.342562408 11.1085376773 -3.8497360358 -0.023745302231 0.02996365297
"""

GAINS = TrackingGains(
    period_s=0.01, k_pos=0.97, k_vel=0.90, k_att=0.80, k_rate=0.60, k_yaw=0.95, k_yawrate=0.80
)


def _trials() -> list[list[dict]]:
    if SHARED.exists():
        data = json.loads(SHARED.read_text())
        assert data["To"] == GAINS.period_s and data["gains"] == {
            k: getattr(GAINS, k) for k in ("k_pos", "k_vel", "k_att", "k_rate", "k_yaw", "k_yawrate")
        }, "vector gains changed"
        return data["controller"]
    trials = []
    for trial in EMBEDDED.strip().split("\n---\n"):
        steps = []
        for block in trial.strip().split("\n\n"):
            v = [float(t) for t in block.split()]
            steps.append(
                dict(
                    s=v[:12],
                    pd_now=v[12:15],
                    pd_next=v[15:18],
                    psid_now=v[18],
                    psid_next=v[19],
                    w=v[20:24],
                    phi_ref=v[24],
                    theta_ref=v[25],
                )
            )
        trials.append(steps)
    return trials


TRIALS = _trials()


@pytest.mark.parametrize("trial", range(len(TRIALS)))
def test_controller_matches_vectors_with_limits_off(trial):
    ctrl = TrackingController(QuadrotorParams.unlimited(), GAINS, limits=False)
    for n, st in enumerate(TRIALS[trial]):
        w = ctrl.step_reference(st["s"], st["pd_now"], st["pd_next"], st["psid_now"], st["psid_next"])
        assert math.isclose(ctrl.phi_ref_rad, st["phi_ref"], abs_tol=1e-8), (n, "phi_ref")
        assert math.isclose(ctrl.theta_ref_rad, st["theta_ref"], abs_tol=1e-8), (n, "theta_ref")
        for i, (a, b) in enumerate(zip(w, st["w"], strict=True)):
            assert abs(a - b) <= 1e-4 * max(1.0, abs(b)), (n, i, a, b)


@pytest.mark.parametrize("trial", range(len(TRIALS)))
def test_plant_reproduces_the_vector_sequences(trial):
    """Ten sub-steps per To, as the vectors were made (theirs RK4; ours is 4th order too)."""
    params = dataclasses.replace(QuadrotorParams.unlimited(), physics_dt_s=0.001)
    steps = TRIALS[trial]
    for n in range(len(steps) - 1):
        quad = Quadrotor(params, steps[n]["s"])
        quad.step(steps[n]["w"], 0.01)
        for i, (a, b) in enumerate(zip(quad.state, steps[n + 1]["s"], strict=True)):
            assert abs(a - b) <= 1e-6 * max(1.0, abs(b)), (n, i, a, b)


def _rk4(s, w, params, dt_s, n):
    h = dt_s / n
    for _ in range(n):
        k1 = derivative(s, w, params)
        k2 = derivative([a + 0.5 * h * b for a, b in zip(s, k1, strict=True)], w, params)
        k3 = derivative([a + 0.5 * h * b for a, b in zip(s, k2, strict=True)], w, params)
        k4 = derivative([a + h * b for a, b in zip(s, k3, strict=True)], w, params)
        s = [a + h / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(s, k1, k2, k3, k4, strict=True)]
    return s


@pytest.mark.parametrize("trial", range(len(TRIALS)))
def test_integrator_is_at_least_as_accurate_as_rk4(trial):
    """One 0.01 s step of ours against classical RK4 at the same step, both against RK4 at 1e-6 s."""
    params = QuadrotorParams.unlimited()
    for st in TRIALS[trial][:3]:
        ref = _rk4(st["s"], st["w"], params, 0.01, 10000)
        quad = Quadrotor(params, st["s"])
        quad.step(st["w"], 0.01)
        ours = max(abs(a - b) for a, b in zip(quad.state, ref, strict=True))
        rk4 = max(abs(a - b) for a, b in zip(_rk4(st["s"], st["w"], params, 0.01, 1), ref, strict=True))
        assert ours <= rk4, (ours, rk4)
