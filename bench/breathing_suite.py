"""The breathing suite: which recordings, with which seeds, in which split.

Fixed before any breathing threshold was tuned on it (see the git history of this file). Every case is one of
the simulator's breathing scenarios (realistic breathing, truth.json `breathing`) in a drawn bedroom
(`room="random"`, some draws fixed: a child's height, a duvet up to the shoulders), written at every
depth-error envelope level of `LEVELS` from the same render (`appliance.sim.simulate_levels`).
TUNE (seeds 3000+) may be looked at while choosing thresholds; HELD-OUT (seeds 7000+) is only ever scored.

Groups:
- ``night``: `quiet-breathing`, a still sleeper for `NIGHT_SECONDS` (normal pauses < 10 s, sighs, shallow
  stretches): coverage, rate error and false apnoea alarms;
- ``event``: `apnoea-central`, `postictal-apnoea`, `hypopnoea`, `obstructive`: apnoeas to alarm on,
  hypopnoeas and obstructive events that must not alarm (rate error and coverage are scored on their quiet
  minutes too).

Two configurations of the same cases (same seeds, bedrooms and breathing): ``depth`` (depth only, at the night
resolution and rates of bench/envelope_suite.py: the estimator reads the core's six region speeds, pixel count
matters little, render cost does) and ``two-rate`` (the daemon's recommended setting: grey/IR frames at
20-25 fps and 160x120 with light events, optical flow on every frame, depth keyframes at 3 fps; names carry
``-tr-``). The two-rate configuration was added 2026-12-25, after the depth one had been scored.

Every placement, posture (supine, left, right, prone), children (1.05-1.35 m) and adults (in beds: no cots),
no duvet / the drawn duvet / a duvet over the chest are cycled so that each appears in every split. Each case
is a dict of `simulate` arguments plus ``name``, ``split``, ``group``, ``child`` and ``duvet``.
"""

LEVELS = (0.0, 0.5, 1.0)
PLACEMENTS = ("foot", "side", "corner", "ceiling")
POSTURES = ("supine", "left", "prone", "right")
FPS = (5.0, 6.0, 8.0, 6.0)
RES = (80, 60)
NIGHT_SECONDS = 900.0
EVENT_SCENARIOS = ("apnoea-central", "postictal-apnoea", "hypopnoea", "obstructive")
CHILD_HEIGHTS = (1.05, 1.2, 1.35)
# Bedding: no duvet, the drawn duvet (waist to lower chest), a duvet up to the shoulders (over the chest).
DUVETS = ("none", "drawn", "chest")

SPLITS = {
    "tune": {"seed0": 3000, "nights": 4, "events": {"apnoea-central": 6, "postictal-apnoea": 4, "hypopnoea": 3,
                                                    "obstructive": 3}},
    "held-out": {"seed0": 7000, "nights": 12, "events": {"apnoea-central": 12, "postictal-apnoea": 8,
                                                         "hypopnoea": 6, "obstructive": 6}},
}


def _case(split, name, group, scenario, seed, i, seconds=None):
    """One case; `i` (its index in the split) cycles placement, posture, fps, sleeper and bedding."""
    child = i % 3 == 1
    duvet = DUVETS[(i // 3 + i) % 3]
    # No cots: a fixed height is not checked against the drawn cot's length (an adult was drawn into one).
    room = {"cot": False}
    if child:
        room["height_m"] = CHILD_HEIGHTS[(i // 3) % len(CHILD_HEIGHTS)]
    else:
        room["height_m"] = 1.5 + 0.1 * ((i * 7) % 5)             # 1.5-1.9 m (not left to the draw: a child)
    if duvet == "chest":
        room["duvet_top"] = 0.55
    case = {"name": name, "split": split, "group": group, "scenario": scenario, "seed": seed, "child": child,
            "fps": FPS[(i + i // 4) % len(FPS)], "res": RES, "placement": PLACEMENTS[i % len(PLACEMENTS)],
            "posture": POSTURES[(i + i // 4) % len(POSTURES)], "blanket": duvet != "none", "duvet": duvet,
            "room": room}
    if seconds is not None:
        case["seconds"] = seconds
    return case


TWO_RATE_FPS = (20.0, 25.0)
TWO_RATE_RES = (160, 120)


def two_rate(case, i):
    """The two-rate variant of a depth case (index `i` in its split): same seed, bedroom and breathing."""
    from bench.envelope_suite import LIGHTS
    return {**case, "name": case["name"].replace(f"{case['split']}-", f"{case['split']}-tr-", 1), "config": "two-rate", "fps": TWO_RATE_FPS[i % 2],
            "res": TWO_RATE_RES, "gray": True, "keyframe_fps": 3.0, "light_events": list(LIGHTS[i % len(LIGHTS)])}


def cases(splits=("tune", "held-out"), config="depth"):
    """Every case of the requested splits in one configuration (``depth`` or ``two-rate``), in a fixed order."""
    if config == "two-rate":
        return [two_rate(c, i) for i, c in enumerate(cases(splits, "depth"))]
    if config != "depth":
        raise ValueError(f"config must be depth or two-rate, got {config!r}")
    out = []
    for split in ("tune", "held-out"):
        if split not in splits:
            continue
        s = SPLITS[split]
        i = 0
        for k in range(s["nights"]):
            out.append(_case(split, f"{split}-night{k:02d}", "night", "quiet-breathing", s["seed0"] + k, i,
                             NIGHT_SECONDS))
            i += 1
        for j, scenario in enumerate(EVENT_SCENARIOS):
            for k in range(s["events"][scenario]):
                out.append(_case(split, f"{split}-{scenario}{k:02d}", "event", scenario,
                                 s["seed0"] + 100 * (j + 1) + k, i))
                i += 1
    return out


if __name__ == "__main__":
    for c in cases():
        print(c)
