"""Depth-error envelope: its statistics, measured on rendered frames (noisy vs clean depth of the same render),
match its drawn parameters; levels differ only in magnitude; the legacy preset is unchanged."""

import dataclasses
import hashlib
import json

import cv2
import numpy as np
import pytest

from appliance.cli import main
from appliance.errors import RecordingError, SimulationError
from appliance.recording import open_recording
from appliance.sim import EnvelopeParams, NoiseParams, Simulation, simulate, simulate_levels
from appliance.sim.noise import ENVELOPE_RANGES, MAGNITUDES, DepthNoise, EnvelopeNoise

RES = (80, 60)
SHAPE = (RES[1], RES[0])


@pytest.fixture(scope="module")
def rendered():
    """Clean renders of a breathing person under a blanket (foot camera): the frames the noise is put on."""
    sim = Simulation("quiet", seed=3, duration_s=4.0, fps=10, res=RES, clean=True)
    return [f.clean for f in sim.frames()]


def only(params, **keep):
    """`params` with every magnitude 0 except those in `keep` (name=value, or name=None: as drawn)."""
    zero = {k: 0.0 for k in MAGNITUDES}
    for k, v in keep.items():
        zero[k] = getattr(params, k) if v is None else v
    return dataclasses.replace(params, **zero)


def run(params, rendered, n, fps=10.0, levels=(1.0,), seed=0):
    """Apply an EnvelopeNoise to n rendered frames (cycled) at fps; ([clean], {level: [noisy]}, {level: [scale]})."""
    nz = EnvelopeNoise(params, SHAPE, fps, rng=seed, levels=levels)
    cl, out, sc = [], {lv: [] for lv in levels}, {lv: [] for lv in levels}
    for i in range(n):
        c = rendered[i % len(rendered)]
        nz.apply(c, i / fps)
        cl.append(c)
        for lv, (d, s) in nz.last_levels.items():
            out[lv].append(d)
            sc[lv].append(s)
    return np.array(cl), {k: np.array(v) for k, v in out.items()}, {k: np.array(v) for k, v in sc.items()}


def discontinuities(c, jump=0.03):
    """Pixels beside a depth step: a second difference along a row or a column above `jump` (the model's
    threshold is 6 cm on their sum, so half of it here marks every step the model sees, and a few more)."""
    out = np.zeros(c.shape, bool)
    for ax in (0, 1):
        dd = np.abs(np.diff(c, 2, axis=ax)) > jump
        sl = [slice(None)] * 2
        for k in range(3):
            sl[ax] = slice(k, c.shape[ax] - 2 + k)
            out[tuple(sl)] |= dd
    return out


def far_from(mask, px):
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) == 0


def tau_from_lag1(x, dt):
    rho = np.corrcoef(x[:-1], x[1:])[0, 1]
    return -dt / np.log(rho)


def test_drawn_parameters_lie_in_the_envelope_and_differ_per_seed():
    draws = [EnvelopeParams.draw(s) for s in range(200)]
    for k, rg in ENVELOPE_RANGES.items():
        if k == "drift_period_s":
            vals = np.concatenate([d.drift_periods_s for d in draws])
        else:
            vals = np.array([getattr(d, k) for d in draws])
        if k == "radial_corner":
            assert (vals < 0).any() and (vals > 0).any()
            vals = np.abs(vals)
        assert vals.min() >= rg[0] and vals.max() <= rg[1], k
        # Spread over the range (200 draws: each end's tenth is reached).
        span = rg[1] - rg[0]
        assert vals.min() < rg[0] + 0.1 * span and vals.max() > rg[1] - 0.1 * span, k
    assert EnvelopeParams.draw(5) == EnvelopeParams.draw(5) != EnvelopeParams.draw(6)
    # One recording = one draw from its seed.
    a = Simulation("quiet", seed=8, duration_s=0.5, res=(32, 24), noise_level=1).noise.p
    b = Simulation("quiet", seed=8, duration_s=0.5, res=(32, 24), noise_level=0.5).noise.p
    c = Simulation("quiet", seed=9, duration_s=0.5, res=(32, 24), noise_level=1).noise.p
    assert a == b != c


@pytest.mark.parametrize("sigma,tau,fps", [(None, None, 10.0), (0.04, 3.0, 5.0), (0.005, 0.3, 20.0)])
def test_scale_jitter_std_and_correlation_time(rendered, sigma, tau, fps):
    p = EnvelopeParams.draw(1)
    p = dataclasses.replace(only(p, scale_sigma=sigma), scale_tau_s=tau or p.scale_tau_s)
    clean, noisy, scales = run(p, rendered, 6000, fps=fps)
    s = np.median(noisy[1.0] / clean, axis=(1, 2)) - 1.0          # measured global scale per frame
    assert np.allclose(s, scales[1.0] - 1.0, atol=1e-6)            # what the truth's depth_scale says
    assert s.std() == pytest.approx(p.scale_sigma, rel=0.15)
    assert tau_from_lag1(s, 1.0 / fps) == pytest.approx(p.scale_tau_s, rel=0.15)


def test_slow_drift_is_bounded_and_slow(rendered):
    p = dataclasses.replace(only(EnvelopeParams.draw(2), drift_max=0.05), drift_periods_s=(120.0, 200.0, 300.0))
    clean, noisy, _ = run(p, rendered, 3000, fps=2.0)             # 25 minutes
    s = np.median(noisy[1.0] / clean, axis=(1, 2)) - 1.0
    assert np.abs(s).max() <= 0.05 + 1e-6
    assert s.max() - s.min() > 0.03                                # it does wander over minutes
    assert np.abs(np.diff(s)).max() < 0.002                         # ... slowly (per 0.5 s)


def test_error_field_sigma_static_part_correlation_and_smoothness(rendered):
    p = only(EnvelopeParams.draw(4), field_sigma_m=0.03)
    p = dataclasses.replace(p, field_static=0.5, field_tau_s=1.0, field_cells=8)
    clean, noisy, _ = run(p, rendered, 3000, fps=10.0)
    e = (noisy[1.0] / clean - 1.0) * 2.5                           # error in m at 2.5 m
    assert e.std(axis=(1, 2)).mean() == pytest.approx(0.03, rel=0.1)
    flat = e.reshape(len(e), -1)
    lag = lambda k: np.mean([np.corrcoef(flat[i], flat[i + k])[0, 1] for i in range(0, len(flat) - k, 7)])
    # corr(lag) = static + (1 - static) exp(-lag / tau)
    assert lag(100) == pytest.approx(0.5, abs=0.1)                  # 10 tau apart: only the static part
    rho = (lag(1) - lag(100)) / (1 - lag(100))
    assert -0.1 / np.log(rho) == pytest.approx(1.0, rel=0.25)
    # Smooth blobs, not white noise; the size follows the blob count.
    assert np.corrcoef(e[:, :, :-1].ravel(), e[:, :, 1:].ravel())[0, 1] > 0.95
    few = run(dataclasses.replace(p, field_cells=5), rendered, 200)[1][1.0] / clean[:200] - 1.0
    many = run(dataclasses.replace(p, field_cells=14), rendered, 200)[1][1.0] / clean[:200] - 1.0

    def crossings(x):     # sign changes along the rows, per row
        return np.mean(np.abs(np.diff(np.sign(x), axis=2)) > 0) * x.shape[2]
    assert crossings(many) > 1.8 * crossings(few)
    assert 1.5 < crossings(few) < 8 and 5 < crossings(many) < 20


def test_pixel_noise_is_white_with_its_sigma(rendered):
    p = only(EnvelopeParams.draw(5), pixel_sigma_m=None)
    clean, noisy, _ = run(p, rendered, 100)
    d = noisy[1.0] - clean
    assert d.std() == pytest.approx(p.pixel_sigma_m, rel=0.03)
    assert abs(np.corrcoef(d[:, :, :-1].ravel(), d[:, :, 1:].ravel())[0, 1]) < 0.03


def test_invalid_and_outlier_fractions(rendered):
    p = only(EnvelopeParams.draw(6), invalid_fraction=None, outlier_fraction=None)
    clean, noisy, _ = run(p, rendered, 400, levels=(1.0, 1.5))
    n = clean.size
    for lv in (1.0, 1.5):
        d = noisy[lv]
        invalid = d == 0
        r = np.abs(d / clean - 1.0)
        outlier = ~invalid & (r > 0.08)
        assert np.array_equal(~invalid & ~outlier, ~invalid & (r == 0))   # nothing else touched
        for frac, want in ((invalid.sum() / n, p.invalid_fraction), (outlier.sum() / n, p.outlier_fraction)):
            assert frac == pytest.approx(lv * want, rel=0.1 + 4 / np.sqrt(lv * want * n))
        assert (r[outlier] <= 1.0 + 1e-6).all() and (r[outlier] >= 1 - 1 / 1.1 - 1e-6).all()
    assert ((noisy[1.5] == 0) | (noisy[1.0] != 0)).all()       # level 1's invalid pixels stay invalid at 1.5


def test_radial_distortion_at_the_corners(rendered):
    p = only(EnvelopeParams.draw(7), radial_corner=-0.03)
    clean, noisy, _ = run(p, rendered, 3000, fps=1.0)            # 50 minutes: it drifts
    e = noisy[1.0] / clean - 1.0
    corner = e[:, [0, 0, -1, -1], [0, -1, 0, -1]].mean(axis=1)
    assert np.abs(e[:, SHAPE[0] // 2, SHAPE[1] // 2]).max() < 2e-4    # none at the centre
    assert -0.03 - 1e-5 <= corner.min() and corner.max() <= -0.6 * 0.03 + 1e-5
    assert corner.max() - corner.min() > 0.3 * 0.4 * 0.03           # drifting (between 60 and 100 %) ...
    assert np.abs(np.diff(corner)).max() < 0.001                     # ... slowly
    h, w = SHAPE
    y, x = np.mgrid[0:h, 0:w]
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    i = 1234                                                          # radial: proportional to r^2
    assert np.allclose(e[i], corner[i] * r2, atol=2e-4)


def test_edge_smear_only_near_discontinuities_and_wider_with_level(rendered):
    p = only(EnvelopeParams.draw(8), edge_blur_px=2.0)
    clean, noisy, _ = run(p, rendered, 10, levels=(1.0, 1.5))
    c = clean[0]
    edge = discontinuities(c)
    assert 0.01 < edge.mean() < 0.3                                   # the render has depth edges
    changed = {lv: np.abs(noisy[lv][0] - c) > 1e-4 for lv in (1.0, 1.5)}
    assert not changed[1.0][far_from(edge, 5)].any() and not changed[1.5][far_from(edge, 7)].any()
    assert changed[1.0][edge].mean() > 0.5
    assert changed[1.5].sum() > 1.2 * changed[1.0].sum()
    assert changed[1.0].mean() < 0.5                                  # the smear is at edges, not everywhere


def test_small_relief_is_flattened_by_its_fraction(rendered):
    p = only(EnvelopeParams.draw(9), flatten_fraction=0.2)
    clean, noisy, _ = run(p, rendered, 10, levels=(1.0, 1.5))
    c = clean[3]
    k = p.flatten_px
    relief = c - cv2.blur(c, (k, k))
    small = (np.abs(relief) > 0.005) & (np.abs(relief) < 0.1)
    assert small.sum() > 50
    for lv in (1.0, 1.5):
        kept = (noisy[lv][3] - cv2.blur(c, (k, k)))[small] / relief[small]     # relief left, per pixel
        assert np.median(kept) == pytest.approx(1 - 0.2 * lv, abs=0.01)


def test_garbage_frames_rate_and_level(rendered):
    p = only(EnvelopeParams.draw(10), glitch_prob=0.04)
    clean, noisy, _ = run(p, rendered, 2000, levels=(1.0, 1.5))
    garbage = {lv: np.abs(np.median(noisy[lv] / clean, axis=(1, 2)) - 1) > 0.01 for lv in (1.0, 1.5)}
    for lv, g in garbage.items():
        assert g.mean() == pytest.approx(0.04 * lv, rel=0.3)
    assert not (garbage[1.0] & ~garbage[1.5]).any()


def test_light_event_rescales_depth_while_it_lasts():
    p = only(EnvelopeParams.draw(11), light_step=0.04)
    sim = Simulation("quiet", seed=2, duration_s=60, fps=2, res=(32, 24), gray=True, light_events=["lights"],
                     noise=p, noise_level=(1.0, 1.5))
    ev = next(e for e in sim.script.events if e["kind"] == "lights")
    (a, b, step), = sim.noise.light_steps
    assert (a, b) == (ev["start"], ev["end"]) and 0.02 <= abs(step) <= 0.04
    for f in sim.frames():
        t = f.index / sim.fps
        for lv, (d, s) in f.levels.items():
            want = 1.0 + lv * step if a <= t < b else 1.0
            assert s == pytest.approx(want, abs=1e-9)
            assert np.median(d / f.clean) == pytest.approx(want, abs=1e-5)


@pytest.fixture(scope="module")
def levels_sim():
    sim = Simulation("gtcs", seed=12, duration_s=12, fps=10, noise_level=(0.0, 0.5, 1.0, 1.5))   # 160x120
    return sim, list(sim.frames())


def test_level_zero_is_clean_and_levels_scale_the_same_draws(levels_sim):
    _, frames = levels_sim
    assert len(frames) > 100
    slopes = {0.5: [], 1.5: []}
    inv = {lv: 0 for lv in (0.5, 1.0, 1.5)}
    garbage = 0
    for f in frames:
        lv = f.levels
        assert np.array_equal(lv[0.0][0], f.clean) and lv[0.0][1] == 1.0
        assert np.array_equal(f.depth, lv[0.0][0])                     # Frame.depth: the first level's
        for k in (0.5, 1.5):
            assert lv[k][1] - 1 == pytest.approx(k * (lv[1.0][1] - 1), abs=1e-12)
        e1 = lv[1.0][0] - f.clean
        ok = (lv[1.5][0] > 0) & (np.abs(e1) < 0.05 * f.clean)            # valid, not an outlier
        ok &= far_from(discontinuities(f.clean), 6)                        # smear is not linear in L
        if ok.mean() < 0.3:
            garbage += 1                                                  # a garbage frame at level 1 or 1.5
            continue
        for k in (0.5, 1.5):
            ek = lv[k][0] - f.clean
            slopes[k].append(np.sum(ek[ok] * e1[ok]) / np.sum(e1[ok] ** 2))
        for k in inv:
            inv[k] += int((lv[k][0] == 0).sum())
    assert garbage <= 0.05 * len(frames)
    assert np.median(slopes[0.5]) == pytest.approx(0.5, rel=0.03)
    assert np.median(slopes[1.5]) == pytest.approx(1.5, rel=0.03)
    assert inv[1.5] / inv[1.0] == pytest.approx(1.5, rel=0.1) and inv[0.5] / inv[1.0] == pytest.approx(0.5, rel=0.1)


def fourth_difference_noise(d, c):
    """Std of white noise in d - c, from the fourth difference along rows where c is smooth (the smooth field,
    scale and distortion cancel in it; white noise's has std sqrt(70) sigma)."""
    k = np.array([1, -4, 6, -4, 1], np.float32)
    d4 = lambda x: sum(k[i] * x[:, :, i:x.shape[2] - 4 + i] for i in range(5))
    ok = np.all([d[:, :, i:d.shape[2] - 4 + i] > 0 for i in range(5)], axis=0)
    ok &= np.abs(d4(c)) < 0.001
    ok &= np.array([far_from(discontinuities(x), 8) for x in c])[:, :, 2:-2]     # away from the smear
    de = d4(d - c)
    ok &= np.abs(de) < 0.2                                              # not an outlier
    assert ok.mean() > 0.3
    return np.std(de[ok]) / np.sqrt(70)


def test_full_envelope_statistics_on_rendered_frames(levels_sim):
    """All components on at once: what still reads cleanly off noisy vs clean depth, at every level."""
    sim, frames = levels_sim
    p = sim.noise.p
    c = np.array([f.clean for f in frames])
    for lv in (0.5, 1.0, 1.5):
        d = np.array([f.levels[lv][0] for f in frames])
        assert (d == 0).mean() == pytest.approx(lv * p.invalid_fraction, rel=0.15, abs=2e-4)
        assert fourth_difference_noise(d, c) == pytest.approx(lv * p.pixel_sigma_m, rel=0.1)
        s = np.array([f.levels[lv][1] for f in frames]) - 1                # global scale, as truth says
        assert s.std() == pytest.approx(lv * p.scale_sigma, rel=0.3)      # 12 s of a 0.3-3 s process


def test_simulate_levels_equals_simulate_per_level_and_shares_the_truth(tmp_path):
    kw = {"seed": 5, "seconds": 3, "fps": 10, "res": (48, 36)}
    outs = simulate_levels("quiet", {0: tmp_path / "l0", 1: tmp_path / "l1", 1.5: tmp_path / "l15"}, **kw)
    assert set(outs) == {0.0, 1.0, 1.5}
    one = simulate("quiet", tmp_path / "one", noise_level=1.5, **kw)
    a, b = open_recording(outs[1.5]), open_recording(one)
    assert np.array_equal(np.asarray(a.depth), np.asarray(b.depth)) and np.array_equal(a.t, b.t)
    ta, tb = (json.loads((o / "truth.json").read_text()) for o in (outs[1.5], one))
    assert ta == tb
    t0 = json.loads((outs[0.0] / "truth.json").read_text())
    t1 = json.loads((outs[1.0] / "truth.json").read_text())
    assert t0["frames"]["t"] == t1["frames"]["t"] == ta["frames"]["t"]
    assert {k: v for k, v in t0.items() if k != "noise"} | {"frames": None} == \
        {k: v for k, v in t1.items() if k != "noise"} | {"frames": None}
    assert (t0["noise"]["preset"], t0["noise"]["level"], t1["noise"]["level"]) == ("envelope", 0.0, 1.0)
    assert t1["noise"]["drawn"] == ta["noise"]["drawn"] == t0["noise"]["drawn"]
    assert ta["noise"]["pixel_sigma_m"] == pytest.approx(1.5 * t1["noise"]["drawn"]["pixel_sigma_m"])
    r0 = open_recording(outs[0.0])
    assert r0.depth.dtype == np.float32 and r0.meta["noise_level"] == 0.0
    assert np.array_equal(np.asarray(r0.depth), np.array([f.clean for f in Simulation(
        "quiet", seed=5, duration_s=3, fps=10, res=(48, 36), noise_level=0).frames()]))
    for bad in ({}, {-1: tmp_path / "x"}, {"one": tmp_path / "y"}, {1: tmp_path / "w", 2: tmp_path / "w"}):
        with pytest.raises(SimulationError):
            simulate_levels("quiet", bad, **kw)
    with pytest.raises(RecordingError, match="l1: exists and is not empty"):
        simulate_levels("quiet", {0.5: tmp_path / "new", 1: tmp_path / "l1"}, **kw)
    assert not (tmp_path / "new").exists()
    with pytest.raises(SimulationError):
        simulate("quiet", tmp_path / "c", clean=True, noise_level=1, **kw)
    with pytest.raises(SimulationError):
        simulate("quiet", tmp_path / "d", noise=NoiseParams(), noise_level=1, **kw)


# Digests of DepthNoise(NoiseParams()) (and a variant with glitches and drops) on the synthetic sequence below,
# taken from the code before the envelope existed (commit 846428c): the legacy model must stay bit-identical.
# They do not depend on the renderer, so scene changes do not move them.
LEGACY_DIGESTS = {
    "default": "c147129c559ddfd423b41ea6f34bb7e1e78b612807c50e5dcf14861e3fd4b2fe",
    "glitchy": "fca38815878f5274afed0a52eba9d896904af69ffd5df71a0b6661a70394aba1",
}


def _synthetic_depth(i, h=120, w=160):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    d = 2.5 + 0.002 * x - 0.003 * y
    d[40:80, 50 + i % 20: 110 + i % 20] -= 0.4 + 0.01 * np.sin(i)
    return d.astype(np.float32)


@pytest.mark.parametrize("name,params", [("default", NoiseParams.legacy()),
                                         ("glitchy", NoiseParams(glitch_prob=0.05, drop_prob=0.1))])
def test_legacy_preset_is_bit_identical_to_before(name, params):
    assert NoiseParams.legacy() == NoiseParams()
    nz = DepthNoise(params, (120, 160), 10.0, rng=np.random.default_rng(1234))
    nz.add_light_events([{"kind": "lights", "start": 1.0, "end": 3.0}, {"kind": "exposure", "start": 0, "end": 9}])
    h = hashlib.sha256()
    tp = -1e9
    for i in range(200):
        if not nz.keep_frame():
            h.update(b"drop")
            continue
        tp = nz.timestamp(i / 10, tp)
        h.update(np.float64(tp).tobytes())
        h.update(nz.apply(_synthetic_depth(i), i / 10).tobytes())
        h.update(np.float64(nz.last_scale).tobytes())
    assert h.hexdigest() == LEGACY_DIGESTS[name]


def test_default_simulate_is_the_legacy_model(tmp_path):
    kw = {"seed": 3, "seconds": 2, "fps": 10, "res": (48, 36)}
    a = open_recording(simulate("quiet", tmp_path / "a", **kw))
    b = open_recording(simulate("quiet", tmp_path / "b", noise=NoiseParams.legacy(), **kw))
    assert np.array_equal(np.asarray(a.depth), np.asarray(b.depth)) and np.array_equal(a.t, b.t)
    truth = json.loads((tmp_path / "a" / "truth.json").read_text())
    assert truth["noise"] == dataclasses.asdict(NoiseParams())        # the old truth format, no new keys
    assert "noise_level" not in a.meta
    # The same frames through DepthNoise(NoiseParams()) by hand, on the noise's own seed stream.
    clean = [f.clean for f in Simulation("quiet", seed=3, duration_s=2, fps=10, res=(48, 36), clean=True).frames()]
    nz = DepthNoise(NoiseParams(), (36, 48), 10.0, rng=np.random.default_rng(np.random.SeedSequence(3).spawn(4)[1]))
    t, depth, tp = [], [], -np.inf
    for i, c in enumerate(clean):
        if nz.keep_frame():
            tp = nz.timestamp(i / 10, tp)
            t.append(tp)
            depth.append(nz.apply(c, i / 10).astype(np.float16))
    assert np.array_equal(a.t, t) and np.array_equal(np.asarray(a.depth), np.array(depth))


def test_cli_noise_level(tmp_path, capsys):
    assert main(["simulate", "quiet", "--out", str(tmp_path / "r"), "--seconds", "1", "--res", "32x24",
                 "--noise-level", "1.5"]) == 0
    truth = json.loads((tmp_path / "r" / "truth.json").read_text())
    assert (truth["noise"]["preset"], truth["noise"]["level"]) == ("envelope", 1.5)
    assert main(["simulate", "quiet", "--out", str(tmp_path / "e"), "--seconds", "1", "--res", "32x24",
                 "--noise", "envelope"]) == 0
    assert json.loads((tmp_path / "e" / "truth.json").read_text())["noise"]["level"] == 1.0
    assert main(["simulate", "quiet", "--out", str(tmp_path / "g"), "--seconds", "1", "--res", "32x24",
                 "--noise", "legacy"]) == 0
    assert "preset" not in json.loads((tmp_path / "g" / "truth.json").read_text())["noise"]
    for extra in (["--noise", "legacy", "--noise-level", "1"], ["--noise-level", "4"],
                  ["--clean", "--noise-level", "1"]):
        capsys.readouterr()
        rc = main(["simulate", "quiet", "--out", str(tmp_path / "x"), "--seconds", "1", *extra])
        assert rc != 0 and "noise" in capsys.readouterr().err
