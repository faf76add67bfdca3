"""The reference study's 11 tasks as joint-angle trajectories: ASL postures formed with the forearm
supinated, held through a pronation and back; object tasks (reach, grasp, lift, release; key pinch;
drinking). Minimum-jerk motion between keyframes (degrees), seeded variability.

Three bimanual tasks for the two-arm model, where the hands meet in front of the chest (each
hand's meeting place solved for by inverse kinematics of the arm):
- ``bottle_cap``: the right hand lifts a bottle, the left hand turns its cap three times;
- ``ball_pass``: the right hand picks up a ball and passes it to the left hand, which sets it down;
- ``lock_and_key``: the left hand holds a padlock, the right hand turns a key in it (key pinch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drakehand.model import ArmHandModel

POSTURE_TASKS = ("asl_a", "asl_b", "asl_d", "asl_f", "asl_l", "asl_o")
OBJECT_TASKS = ("grasp_ball", "grasp_bottle", "grasp_disk", "key_pinch", "drinking")
TASKS = POSTURE_TASKS + OBJECT_TASKS
BIMANUAL_TASKS = ("bottle_cap", "ball_pass", "lock_and_key")  # both arms (load_model("both"))
ALL_TASKS = TASKS + BIMANUAL_TASKS
FINGERS = ("index", "middle", "ring", "little")
_FINGER_NUMBER = {"index": 2, "middle": 3, "ring": 4, "little": 5}


def paradigm_of(task: str) -> str:
    """"posture" for the ASL letters, "object" for the object tasks (bimanual ones included)."""
    if task in POSTURE_TASKS:
        return "posture"
    if task in OBJECT_TASKS or task in BIMANUAL_TASKS:
        return "object"
    raise ValueError(f"unknown task '{task}'; expected one of {list(ALL_TASKS)}")


THORAX_ORIGIN_W = np.array([0.0, 0.0, 1.10])  # jugular notch of a seated adult, m


# -------------------------------------------------------------------------------------------------
# Postures (degrees) and task timelines
# -------------------------------------------------------------------------------------------------
def _hand(mcp=0.0, pip=0.0, dip=0.0, abd=0.0, fingers=FINGERS, **extra) -> dict[str, float]:
    out = {}
    for f in fingers:
        n = _FINGER_NUMBER[f]
        out.update({f"mcp{n}_flex": mcp, f"pip{n}_flex": pip, f"dip{n}_flex": dip, f"mcp{n}_abd": abd})
    out.update(extra)
    return out


def _thumb(cmc_flex, cmc_abd, mcp_flex, ip_flex, mcp_abd=0.0) -> dict[str, float]:
    return dict(cmc1_flex=cmc_flex, cmc1_abd=cmc_abd, mcp1_flex=mcp_flex, ip1_flex=ip_flex,
                mcp1_abd=mcp_abd)


REST_ARM = dict(elv_angle=60.0, shoulder_elv=15.0, shoulder_rot=10.0, elbow_flexion=95.0,
                pro_sup=-55.0, deviation=0.0, flexion=-10.0)
# Two arms rest apart: the elevation plane nearer the frontal plane, each hand on its own thigh
# (with REST_ARM's the two hands would meet at the midline).
BILATERAL_REST_ARM = {**REST_ARM, "elv_angle": 15.0}
RELAXED_HAND = {**_hand(20, 25, 10), **_thumb(10, 15, 10, 10)}
OPEN_HAND = {**_hand(-5, 5, 0, 8), **_thumb(-10, 35, 0, 0)}
PRESENT_ARM = dict(elv_angle=70.0, shoulder_elv=25.0, shoulder_rot=0.0, elbow_flexion=125.0,
                   deviation=0.0, flexion=0.0)

ASL_SHAPES: dict[str, dict[str, float]] = {
    "asl_a": {**_hand(85, 95, 50), **_thumb(5, 10, 15, 10)},
    "asl_b": {**_hand(3, 0, 0), "mcp4_abd": -3.0, "mcp5_abd": -3.0, **_thumb(35, 10, 45, 30)},
    "asl_d": {**_hand(70, 80, 40, fingers=("middle", "ring", "little")), **_hand(5, 0, 0, fingers=("index",)),
              **_thumb(30, 30, 30, 20)},
    "asl_f": {**_hand(5, 3, 0, 10, fingers=("middle", "ring", "little")),
              **_hand(50, 60, 40, fingers=("index",)), **_thumb(25, 35, 20, 25)},
    "asl_l": {**_hand(85, 95, 50, fingers=("middle", "ring", "little")), **_hand(0, 0, 0, fingers=("index",)),
              **_thumb(-20, 40, 0, 0)},
    "asl_o": {**_hand(40, 60, 35), **_thumb(25, 35, 25, 25)},
}

_GRASPS = {
    "grasp_ball": {**_hand(35, 40, 25, 10), **_thumb(30, 40, 20, 15)},
    "grasp_bottle": {**_hand(45, 60, 30), **_thumb(30, 30, 15, 15)},
    "grasp_disk": {**_hand(40, 30, 15, 5), **_thumb(25, 35, 20, 15)},
    "key_pinch": {**_hand(60, 80, 40, fingers=("middle", "ring", "little")),
                  **_hand(45, 70, 30, fingers=("index",)), **_thumb(20, 10, 20, 20)},
    "drinking": {**_hand(45, 55, 30), **_thumb(30, 30, 15, 15)},
}
_REACH_ARM = {
    "grasp_ball": dict(elv_angle=80.0, shoulder_elv=35.0, shoulder_rot=5.0, elbow_flexion=60.0,
                       pro_sup=-35.0, flexion=-20.0),
    "grasp_bottle": dict(elv_angle=75.0, shoulder_elv=35.0, shoulder_rot=0.0, elbow_flexion=60.0,
                         pro_sup=0.0, flexion=-15.0),
    "grasp_disk": dict(elv_angle=80.0, shoulder_elv=32.0, shoulder_rot=10.0, elbow_flexion=65.0,
                       pro_sup=-70.0, flexion=-10.0),
    "key_pinch": dict(elv_angle=75.0, shoulder_elv=30.0, shoulder_rot=0.0, elbow_flexion=75.0,
                      pro_sup=30.0, flexion=0.0),
    "drinking": dict(elv_angle=75.0, shoulder_elv=35.0, shoulder_rot=0.0, elbow_flexion=62.0,
                     pro_sup=0.0, flexion=-15.0),
}


@dataclass(frozen=True)
class _Timeline:
    keyframes: list  # (time s, {coordinate: degrees}) postures, or {side: {coordinate: degrees}}
    hold: list  # (start, end) s of a held ASL posture
    grasp: list  # (grasp time, release time) s, or (grasp, release, side) for bimanual tasks


def _repetition(task: str, start: float, period: float, rng, rest_arm=REST_ARM) -> _Timeline:
    """Keyframes of one repetition of a task, starting at ``start`` and lasting ``period`` s."""
    jitter = lambda: rng.uniform(-0.04, 0.04) * period  # noqa: E731
    vary = lambda posture, sd=4.0: {k: v + rng.normal(scale=sd) for k, v in posture.items()}  # noqa: E731
    rest = {**rest_arm, **RELAXED_HAND}
    t = lambda fraction: start + fraction * period + (jitter() if 0 < fraction < 1 else 0.0)  # noqa: E731
    if task in POSTURE_TASKS:
        shape = vary(ASL_SHAPES[task], 3.0)
        supinated = {**vary(PRESENT_ARM, 3.0), "pro_sup": 75.0 + rng.normal(scale=4), **shape}
        pronated = {**supinated, "pro_sup": -75.0 + rng.normal(scale=4)}
        t_formed, t_pronated, t_back = t(0.22), t(0.50), t(0.78)
        keyframes = [(start, rest), (t_formed, supinated), (t(0.30), supinated),
                     (t_pronated, pronated), (t_back, supinated), (start + period, rest)]
        return _Timeline(keyframes, [(t(0.30), t_back)], [])
    reach = {**REST_ARM, **vary(_REACH_ARM[task], 3.0), **OPEN_HAND}
    grasp = {**reach, **vary(_GRASPS[task], 3.0)}
    if task == "key_pinch":
        turned = {**grasp, "pro_sup": grasp["pro_sup"] - 110.0, "shoulder_rot": grasp["shoulder_rot"] + 25.0}
        t_grasp, t_release = t(0.30), t(0.80)
        keyframes = [(start, rest), (t(0.22), reach), (t_grasp, grasp), (t(0.55), turned),
                     (t(0.75), grasp), (t_release, reach), (start + period, rest)]
        return _Timeline(keyframes, [], [(t_grasp, t_release)])
    if task == "drinking":
        mouth = {**grasp, "elv_angle": 85.0, "shoulder_elv": 40.0, "elbow_flexion": 135.0,
                 "pro_sup": 10.0, "flexion": 0.0, "shoulder_rot": -5.0}
        t_grasp, t_release = t(0.30), t(0.80)
        keyframes = [(start, rest), (t(0.22), reach), (t_grasp, grasp), (t(0.48), mouth),
                     (t(0.58), mouth), (t(0.75), grasp), (t_release, reach), (start + period, rest)]
        return _Timeline(keyframes, [], [(t_grasp, t_release)])
    lifted = {**grasp, "shoulder_elv": grasp["shoulder_elv"] + 10.0,
              "elbow_flexion": grasp["elbow_flexion"] + 20.0}
    t_grasp, t_release = t(0.30), t(0.75)
    keyframes = [(start, rest), (t(0.22), reach), (t_grasp, grasp), (t(0.45), lifted),
                 (t(0.55), lifted), (t(0.70), grasp), (t_release, reach), (start + period, rest)]
    return _Timeline(keyframes, [], [(t_grasp, t_release)])


# Where the hands meet, in the thorax frame (m; x anterior, y left, z up, origin at the jugular
# notch): the wrist centre of each hand at each phase of a bimanual task.
_MEET = {
    "bottle_cap": {"right": (0.36, -0.10, -0.33), "left": (0.36, -0.05, -0.17)},
    "ball_pass": {"right": (0.38, -0.07, -0.24), "left": (0.38, 0.07, -0.24)},
    "lock_and_key": {"right": (0.36, -0.06, -0.27), "left": (0.38, 0.07, -0.22)},
}
_PICK = {"right": (0.40, -0.22, -0.38), "left": (0.40, 0.22, -0.38)}  # reach to the table
_CAP_GRIP = {**_hand(35, 45, 25, 5), **_thumb(30, 40, 20, 20)}
_BIMANUAL_ARM = dict(pro_sup=0.0, deviation=0.0, flexion=-10.0)


def _bimanual_repetition(task: str, start: float, period: float, rng, reach) -> _Timeline:
    """Keyframes {side: posture} of one repetition of a bimanual task; ``reach(side, posture,
    target)`` returns the posture with its shoulder and elbow placed so the wrist centre is at the
    target (thorax frame)."""
    jitter = lambda: rng.uniform(-0.03, 0.03) * period  # noqa: E731
    vary = lambda posture, sd=3.0: {k: v + rng.normal(scale=sd) for k, v in posture.items()}  # noqa: E731
    t = lambda fraction: start + fraction * period + (jitter() if 0 < fraction < 1 else 0.0)  # noqa: E731
    rest = {**BILATERAL_REST_ARM, **RELAXED_HAND}
    meet = {side: tuple(np.add(xyz, rng.normal(scale=0.01, size=3))) for side, xyz in _MEET[task].items()}

    def at(side, target, hand, **arm):
        return reach(side, {**_BIMANUAL_ARM, **arm, **vary(hand)}, target)

    if task == "bottle_cap":
        grip = _GRASPS["grasp_bottle"]
        right_pick, right_held = at("right", _PICK["right"], grip), at("right", meet["right"], grip)
        left_open = at("left", meet["left"], OPEN_HAND, pro_sup=-20.0)
        left_cap = {**at("left", meet["left"], _CAP_GRIP, pro_sup=-20.0)}
        turned = {**left_cap, "pro_sup": left_cap["pro_sup"] + 45.0}
        keys = [(start, {"right": rest, "left": rest}),
                (t(0.15), {"right": right_pick, "left": rest}),
                (t(0.28), {"right": right_held, "left": left_open})]
        for k, phase in enumerate(np.linspace(0.36, 0.66, 6)):
            keys.append((t(phase), {"right": right_held, "left": turned if k % 2 else left_cap}))
        keys += [(t(0.74), {"right": right_held, "left": left_open}),
                 (t(0.86), {"right": right_pick, "left": rest}),
                 (start + period, {"right": rest, "left": rest})]
        return _Timeline(keys, [], [(t(0.15), t(0.86), "right")])
    if task == "ball_pass":
        ball = _GRASPS["grasp_ball"]
        right_pick, right_meet = at("right", _PICK["right"], ball), at("right", meet["right"], ball)
        left_meet, left_put = at("left", meet["left"], ball), at("left", _PICK["left"], ball)
        left_open = at("left", meet["left"], OPEN_HAND)
        right_open = at("right", meet["right"], OPEN_HAND)
        t_pick, t_pass, t_put = t(0.18), t(0.50), t(0.78)
        keys = [(start, {"right": rest, "left": rest}),
                (t_pick, {"right": right_pick, "left": rest}),
                (t(0.40), {"right": right_meet, "left": left_open}),
                (t_pass, {"right": right_meet, "left": left_meet}),
                (t(0.60), {"right": right_open, "left": left_meet}),
                (t_put, {"right": rest, "left": left_put}),
                (t(0.88), {"right": rest, "left": at("left", _PICK["left"], OPEN_HAND)}),
                (start + period, {"right": rest, "left": rest})]
        return _Timeline(keys, [], [(t_pick, t_pass, "right"), (t_pass, t_put, "left")])
    # lock_and_key: the left hand holds the lock, the right turns the key in it (key pinch)
    lock = {**_hand(50, 60, 35), **_thumb(35, 30, 20, 20)}
    pinch = _GRASPS["key_pinch"]
    left_hold = at("left", meet["left"], lock, pro_sup=-30.0)
    right_key = at("right", meet["right"], pinch, pro_sup=30.0)
    turned = {**right_key, "pro_sup": right_key["pro_sup"] - 90.0}
    t_grasp, t_release = t(0.18), t(0.85)
    keys = [(start, {"right": rest, "left": rest}),
            (t_grasp, {"right": rest, "left": left_hold}),
            (t(0.32), {"right": right_key, "left": left_hold}),
            (t(0.50), {"right": turned, "left": left_hold}),
            (t(0.68), {"right": right_key, "left": left_hold}),
            (t(0.76), {"right": rest, "left": left_hold}),
            (t_release, {"right": rest, "left": rest}),
            (start + period, {"right": rest, "left": rest})]
    return _Timeline(keys, [], [(t_grasp, t_release, "left")])


def _reacher(model: ArmHandModel):
    """``reach(side, posture, target)``: the posture (degrees, one-arm names) with elevation plane,
    elevation, rotation and elbow flexion solved (bounded least squares, thorax at the origin) so
    that the side's wrist centre is at ``target`` (m, thorax frame), the rest as given."""
    from scipy.optimize import least_squares

    solved = ("elv_angle", "shoulder_elv", "shoulder_rot", "elbow_flexion")

    def reach(side, posture, target):
        q = model.neutral_coordinates()
        for name, value in posture.items():
            q[model.coordinate_index(model.coordinate_name(side, name))] = np.radians(value)
        columns = model.coordinate_index([model.coordinate_name(side, n) for n in solved])
        marker = [model.marker_name(side, "wrist_center")]
        start = np.radians([REST_ARM[n] for n in solved])
        prior = np.radians([70.0, 35.0, 0.0, 90.0])

        def residual(x):
            q[columns] = x
            p = model.marker_kinematics(q, markers=marker, with_jacobians=False).positions[0, 0]
            return np.r_[p - target, 0.02 * (x - prior)]  # a mild pull to a natural posture

        lo = model.lower_limits[columns] + np.radians(5.0)
        hi = model.upper_limits[columns] - np.radians(5.0)
        x = least_squares(residual, np.clip(start, lo, hi), bounds=(lo, hi)).x
        return {**posture, **dict(zip(solved, np.degrees(x)))}

    return reach


MIN_KEYFRAME_GAP_S = 0.2  # s between consecutive keyframes, at most 4 % of a repetition


def task_coordinates(model: ArmHandModel, task: str, times: np.ndarray, *, repetitions: int = 3,
                     seed: int = 0, min_keyframe_gap_s: float = MIN_KEYFRAME_GAP_S) -> tuple[np.ndarray, _Timeline]:
    """(F, n_coordinates) coordinates (rad, m) of ``repetitions`` repetitions of ``task`` over ``times``.

    Minimum-jerk motion between keyframes, small smooth variability on every joint, a seated
    thorax with slow sway; clipped 4 degrees inside the joint limits. Each keyframe's time is
    jittered by up to 4 % of a repetition; consecutive keyframes are then kept at least
    ``min_keyframe_gap_s`` apart (at most 4 % of a repetition), so that no joint moves faster than
    a minimum-jerk movement over that time (80 deg in 0.2 s peaks at 750 deg/s, 25 deg per frame at
    30 fps). With 0, the jittered times are used as drawn: neighbouring keyframes may then meet or
    change places, and a finger may move 80 deg from one frame to the next (the world of
    2026-12-25 and before).
    """
    if not (np.isfinite(min_keyframe_gap_s) and min_keyframe_gap_s >= 0):
        raise ValueError(f"min_keyframe_gap_s: expected a finite number >= 0, got {min_keyframe_gap_s}")
    paradigm_of(task)
    bimanual = task in BIMANUAL_TASKS
    if bimanual and set(model.sides) != {"right", "left"}:
        raise ValueError(f"task '{task}' needs both arms: load_model('both')")
    reach = _reacher(model) if bimanual else None
    rest_arm = REST_ARM if len(model.sides) == 1 else BILATERAL_REST_ARM
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    duration = float(times[-1] - times[0]) + (times[1] - times[0] if len(times) > 1 else 0.0)
    period = duration / repetitions
    keyframes, hold, grasp = [], [], []
    for r in range(repetitions):
        start = times[0] + r * period
        rep = (_bimanual_repetition(task, start, period, rng, reach) if bimanual
               else _repetition(task, start, period, rng, rest_arm))
        keyframes += rep.keyframes if r == 0 else rep.keyframes[1:]
        hold += rep.hold
        grasp += rep.grasp
    if min_keyframe_gap_s > 0:
        keyframes, hold, grasp = _spaced(keyframes, hold, grasp, min(min_keyframe_gap_s, 0.04 * period))
    names = model.coordinate_names
    q = np.zeros((len(times), len(names)))
    key_t = np.array([k[0] for k in keyframes])
    base = set(model.coordinates_in(model.base_group))
    # A one-arm task is done by the model's first side (the right arm of the two-arm model); the
    # other arm rests.
    active = model.sides[0]
    resting = {**rest_arm, **RELAXED_HAND}
    for i in range(len(names)):
        if i in base:
            continue
        side, one_arm_name = model.coordinate_sides[i], model.coordinate_base_names[i]
        values = np.array([(k[1][side] if bimanual else k[1] if side == active else resting).get(
            one_arm_name, 0.0) for k in keyframes])
        q[:, i] = np.radians(_min_jerk(times, key_t, values))
    # natural variability: two slow sinusoids of about 1.5 deg per joint
    for i in range(len(names)):
        if i not in base:
            for _ in range(2):
                q[:, i] += np.radians(rng.uniform(0.5, 1.5)) * np.sin(
                    2 * np.pi * rng.uniform(0.1, 0.6) * times + rng.uniform(0, 2 * np.pi))
    # a seated thorax: its origin near THORAX_ORIGIN_W, small roll, pitch and yaw, slow sway
    origin = [THORAX_ORIGIN_W[k] + rng.normal(scale=0.02) for k in range(3)]
    angles = [np.radians(rng.normal(scale=sd)) for sd in (2.0, 3.0, 5.0)]  # roll, pitch, yaw
    start = np.r_[origin, angles]
    sway = np.r_[np.full(3, 0.01), np.full(3, np.radians(1.5))]
    for i, base_value, amplitude in zip(np.r_[model.base_translation_index, model.base_rotation_index],
                                        start, sway):
        q[:, i] = base_value + amplitude * np.sin(
            2 * np.pi * rng.uniform(0.05, 0.2) * times + rng.uniform(0, 2 * np.pi))
    # Inside the limits by more than a fit's typical error, so that a fit held at a limit is a
    # finding (drakehand.health's joint_at_limit), not the truth.
    margin = np.minimum(np.radians(4.0), 0.1 * (model.upper_limits - model.lower_limits))
    q = np.clip(q, model.lower_limits + margin, model.upper_limits - margin)
    return q, _Timeline(keyframes, hold, grasp)


def _spaced(keyframes: list, hold: list, grasp: list, gap: float) -> tuple[list, list, list]:
    """The keyframes with each at least ``gap`` s after the one before (moved later where not), and
    the hold and grasp windows' times moved with them (piecewise linearly between keyframes)."""
    drawn = np.array([k[0] for k in keyframes])
    spaced = drawn.copy()
    for k in range(1, len(spaced)):
        spaced[k] = max(spaced[k], spaced[k - 1] + gap)
    order = np.argsort(drawn, kind="stable")
    move = lambda t: float(np.interp(t, drawn[order], spaced[order]))  # noqa: E731
    return ([(float(t), posture) for t, (_, posture) in zip(spaced, keyframes)],
            [(move(a), move(b)) for a, b in hold],
            [(move(w[0]), move(w[1]), *w[2:]) for w in grasp])


def _min_jerk(t: np.ndarray, key_t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Piecewise minimum-jerk interpolation through (key_t, values), constant outside."""
    k = np.clip(np.searchsorted(key_t, t, side="right") - 1, 0, len(key_t) - 2)
    span = key_t[k + 1] - key_t[k]
    s = np.clip((t - key_t[k]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    w = s**3 * (10 - 15 * s + 6 * s**2)
    return values[k] + w * (values[k + 1] - values[k])
