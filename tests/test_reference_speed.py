"""The reference speed on synthetic wheel and accelerometer signals (ecu.core.reference_speed)."""

from __future__ import annotations

import dataclasses
import math
import random

from ecu.config4w import FourChannelConfig
from ecu.core import reference_speed as ref_mod
from ecu.core.reference_speed import ReferenceSpeed

R = 0.344
DT = 1e-3


def _run(ref, n, speed, *, slip=lambda k, i: 0.0, offset=0.05, noise=0.05, braking=lambda k: False,
         abs_any=lambda k: False, radius=(1.0, 1.0, 1.0, 1.0), accel=None, wheel_hook=None, inertial_ok=True,
         seed=3, start=0):
    """Feed ``n`` periods; ``speed(k)`` the true speed; returns the list of (true, estimate) per period."""
    rng = random.Random(seed)
    out = []
    w = [0.0] * 4
    ok = [True] * 4
    for k in range(start, start + n):
        v = speed(k)
        a_true = (speed(k + 1) - v) / DT if accel is None else accel(k)
        for i in range(4):
            w[i] = max(0.0, v * (1.0 - slip(k, i)) / (R * radius[i]) + rng.gauss(0.0, 0.02))
        if wheel_hook is not None:
            wheel_hook(k, w)
        ax = a_true + offset + rng.gauss(0.0, noise)
        est = ref.update(w, ok, ax, 0.0, inertial_ok, braking(k), abs_any(k))
        out.append((v, est))
    return out


def _rolling_then_braking(decel=8.0, v0=30.0, roll_s=1.0, drag=0.2):
    t_b = int(roll_s / DT)

    def speed(k):
        if k <= t_b:
            return v0 - drag * k * DT
        v1 = v0 - drag * t_b * DT
        return max(0.0, v1 - decel * (k - t_b) * DT)

    return speed, t_b


def _abs_slip(t_b, ref=None):
    """Every wheel slips between 0.08 and 0.22 (an ABS cycle per wheel, out of phase) once braking starts; the
    wheel the reference re-anchors on rolls freely (slip 0.3 %)."""
    def slip(k, i):
        if k <= t_b:
            return 0.0
        if ref is not None and ref.anchor_wheel == i:
            return 0.003
        return 0.15 + 0.07 * math.sin(2 * math.pi * 8.0 * k * DT + i * 1.3)
    return slip


def test_offset_is_learnt_while_rolling_unbraked():
    ref = ReferenceSpeed(FourChannelConfig())
    speed, t_b = _rolling_then_braking()
    _run(ref, t_b, speed, offset=0.05)
    assert abs(ref.offset_mps2 - 0.05) < 0.01
    ref2 = ReferenceSpeed(FourChannelConfig())
    _run(ref2, t_b, speed, offset=-0.04)
    assert abs(ref2.offset_mps2 + 0.04) < 0.01


def test_tracks_a_braked_car_whose_wheels_all_slip():
    ref = ReferenceSpeed(FourChannelConfig())
    speed, t_b = _rolling_then_braking(decel=8.0)
    n = int(4.6 / DT)
    res = _run(ref, n, speed, slip=_abs_slip(t_b, ref), braking=lambda k: k > t_b, abs_any=lambda k: k > t_b + 30)
    errs = [abs(e - v) / v for k, (v, e) in enumerate(res) if k > t_b and v > 5.0]
    assert len(errs) > 2500
    rms = math.sqrt(sum(x * x for x in errs) / len(errs))
    assert rms < 0.01 and max(errs) < 0.03
    # the fastest wheel alone would be 8 % low or worse: the estimate is not the wheels'
    assert rms < 0.08 / 4


def test_offset_not_learnt_is_what_makes_it_drift():
    """Without the learning (offset 0.3 m/s^2 appears only when braking) the same stop drifts: the test above
    can fail."""
    ref = ReferenceSpeed(FourChannelConfig())
    speed, t_b = _rolling_then_braking(decel=8.0)
    _run(ref, t_b, speed, offset=0.0)
    res = _run(ref, int(3.0 / DT), speed, slip=_abs_slip(t_b), braking=lambda k: True, abs_any=lambda k: True,
               offset=0.3, start=t_b)
    errs = [abs(e - v) / v for v, e in res if v > 5.0]
    assert max(errs) > 0.03


def test_radius_error_is_learnt_on_that_wheel_only():
    ref = ReferenceSpeed(FourChannelConfig())
    speed, t_b = _rolling_then_braking()
    _run(ref, t_b, speed, radius=(1.0, 1.03, 1.0, 1.0))
    assert abs(ref.radius_scale[1] - 1.03) < 0.005
    for i in (0, 2, 3):
        assert abs(ref.radius_scale[i] - 1.0) < 0.003


def test_radius_scale_is_bounded_by_the_tolerance():
    ref = ReferenceSpeed(FourChannelConfig())
    speed, t_b = _rolling_then_braking()
    _run(ref, t_b, speed, radius=(1.0, 1.0, 1.0, 1.045))
    assert ref.radius_scale[3] <= 1.03 + 1e-12


def test_no_radius_learning_while_braking():
    ref = ReferenceSpeed(FourChannelConfig())
    speed, t_b = _rolling_then_braking()
    _run(ref, 800, speed, slip=lambda k, i: 0.1 if i == 0 else 0.0, braking=lambda k: True)
    assert ref.radius_scale == [1.0] * 4


def test_a_wheel_speed_spike_is_rejected():
    cfg = FourChannelConfig()
    speed, t_b = _rolling_then_braking(decel=8.0)
    spikes = {t_b + 500 + 100 * j for j in range(5)}

    def hook(k, w):
        if k in spikes:
            w[2] += 20.0  # +6.9 m/s on one sample

    runs = []
    for h in (None, hook):
        ref = ReferenceSpeed(cfg)
        runs.append(_run(ref, int(2.5 / DT), speed, slip=_abs_slip(t_b), braking=lambda k: k > t_b,
                         abs_any=lambda k: k > t_b + 30, wheel_hook=h))
    diff = max(abs(a[1] - b[1]) for a, b in zip(*runs))
    assert diff < 0.02


def test_a_sustained_step_is_believed_after_the_resync():
    """A real level change (the reference was too low) is followed within the plausibility window."""
    ref = ReferenceSpeed(FourChannelConfig())
    speed = lambda k: 20.0  # noqa: E731
    _run(ref, 1000, speed)
    ref.speed_mps = 17.0  # a reference 15 % low while braking
    res = _run(ref, 300, speed, slip=lambda k, i: 0.0, braking=lambda k: True, abs_any=lambda k: True, start=1000)
    assert abs(res[-1][1] - 20.0) < 0.2


def test_reanchoring_on_a_long_low_mu_stop():
    """Ice (1 m/s^2) with an offset that grew by the assumed residual (accel_drift_mps2) after learning: a rear
    wheel is under-braked now and then and the estimate follows it back, within twice the anchor threshold;
    without the anchor (threshold out of reach) the drift is larger."""
    speed, t_b = _rolling_then_braking(decel=1.0, v0=25.0)
    n = int(15.0 / DT)
    results = []
    for frac in (0.005, 0.1):
        cfg = FourChannelConfig()
        cfg = dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, anchor_drift_frac=frac))
        ref = ReferenceSpeed(cfg)
        _run(ref, t_b, speed, offset=0.05)
        anchored = set()

        def slip(k, i, ref=ref, anchored=anchored):
            if ref.anchor_wheel == i:
                anchored.add(i)
                return 0.003
            return 0.2

        res = _run(ref, n, speed, slip=slip, offset=0.06, braking=lambda k: True, abs_any=lambda k: True,
                   start=t_b)
        errs = [abs(e - v) / v for v, e in res if v > 6.0]
        results.append((max(errs), ref.anchors, anchored))
    (err_anchor, n_anchor, wheels), (err_free, n_free, _) = results
    assert n_anchor >= 2 and wheels == {2, 3}
    assert n_free == 0
    assert err_anchor < 2 * 0.005 < err_free


def test_wheels_only_reference_without_the_inertial_sensor():
    ref = ReferenceSpeed(FourChannelConfig())
    speed, t_b = _rolling_then_braking(decel=8.0)
    res = _run(ref, int(2.0 / DT), speed, slip=lambda k, i: 0.01 if k > t_b else 0.0, inertial_ok=False,
               braking=lambda k: k > t_b, offset=5.0)
    errs = [abs(e - v) / v for v, e in res if v > 5.0]
    assert max(errs) < 0.03  # the accelerometer's garbage (offset 5 m/s^2) is not used
    assert ref.offset_mps2 == 0.0


def test_an_unsettled_anchor_takes_the_rest_of_the_spin_up():
    """Ice, the estimate drifting high (an offset grown after learning), and an anchored wheel that spins up from
    slip 0.3 with the 0.12 s time constant of a free wheel on ice at ~15 m/s: it has not settled at anchor_max_s.
    The rest of its exponential spin-up corrects the estimate down; a wheel that could only lift it (the decay
    ratio out of reach) leaves the drift in.  The compiled update does the same, bit for bit."""
    speed, t_b = _rolling_then_braking(decel=1.0, v0=25.0)
    n = int(14.0 / DT)

    def run(cls):
        ref = cls(FourChannelConfig())
        _run(ref, t_b, speed, offset=0.05)
        start: dict[int, int] = {}
        seen = []

        def slip(k, i):
            if ref.anchor_wheel == i:
                k0 = start.setdefault(ref.anchors, k)
                return 0.3 * math.exp(-(k - k0) * DT / 0.12)
            return 0.3

        ended: list[int] = []  # the period the first anchor ended in

        def hook(k, w):
            seen.append(ref._anchor_n)
            if ref.anchors and not ended:
                ended.append(k - t_b)

        res = _run(ref, n, speed, slip=slip, offset=0.058, braking=lambda k: True, abs_any=lambda k: True,
                   start=t_b, wheel_hook=hook)
        v, e = res[ended[0]]  # just after the first anchor
        return res, ref.anchors, max(seen), (e - v) / v

    res, anchors, longest, err = run(ref_mod.PyReferenceSpeed)
    assert anchors >= 1 and longest == ref_mod.PyReferenceSpeed(FourChannelConfig())._anchor_max_n
    fast, _, _, _ = run(ReferenceSpeed)
    assert [e for _, e in fast] == [e for _, e in res]
    decay_max = ref_mod._ANCHOR_DECAY_MAX
    try:
        ref_mod._ANCHOR_DECAY_MAX = 0.0
        _, _, _, err_lift = run(ref_mod.PyReferenceSpeed)
    finally:
        ref_mod._ANCHOR_DECAY_MAX = decay_max
    # the drift before the anchor was ~0.4 %: the rest of the spin-up takes most of it out, a lift none
    assert abs(err) < 0.1 * err_lift and err_lift > 0.003
