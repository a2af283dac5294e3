"""Task registry and the paper's rewards."""

import math

import numpy as np
import pytest
import torch

from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.geometry import GEOMETRIES
from limt_lerobot.tasks.registry import (
    ALL_TASKS,
    CALVIN_ONLY_TASKS,
    PLAY_TASKS,
    TARGET_TASKS,
    get_task,
    task_index,
    task_of_instruction,
)
from limt_lerobot.tasks.rewards import BETA_B, BETA_C, F_S, reward_np, reward_torch, task_ids
from limt_lerobot.tasks.rules import (
    LIFT_HEIGHT,
    PUSH_DISTANCE,
    ROTATE_DEGREES,
    ContactRule,
    DoorRule,
    LiftRule,
    LightRule,
    PushRule,
    RotateRule,
)


def _scene(**kw):
    s = np.zeros(S.SCENE_OBS_DIM, np.float32)
    for k, v in kw.items():
        s[getattr(S, k.upper())] = v
    return s


def test_registry_shape():
    assert TARGET_TASKS == (
        "open_drawer",
        "close_drawer",
        "move_slider_left",
        "move_slider_right",
        "turn_on_lightbulb",
        "turn_on_led",
    )
    assert len(PLAY_TASKS) - len(TARGET_TASKS) >= 8
    assert len(ALL_TASKS) == 34  # CALVIN's task set, so converted data keeps its names
    for name in PLAY_TASKS:
        t = get_task(name)
        assert len(t.train_instructions) >= 10, name
        assert len(set(t.train_instructions)) == len(t.train_instructions), name
        assert t.val_instruction and t.val_instruction not in t.train_instructions, name
        assert task_of_instruction(t.val_instruction) == name
    for name in CALVIN_ONLY_TASKS:
        assert not get_task(name).in_playtable


def test_unknown_task_names_the_value():
    with pytest.raises(ValueError, match="open_the_fridge"):
        get_task("open_the_fridge")
    with pytest.raises(ValueError, match="known tasks"):
        task_index("nope")


def test_calvin_thresholds():
    od, cd = get_task("open_drawer"), get_task("close_drawer")
    assert od.success(_scene(drawer=0.0), _scene(drawer=0.121))
    assert not od.success(_scene(drawer=0.0), _scene(drawer=0.119))
    assert not od.success(_scene(drawer=0.10), _scene(drawer=0.22))  # only +0.12: not strictly more
    assert cd.success(_scene(drawer=0.2), _scene(drawer=0.07))
    assert not cd.success(_scene(drawer=0.2), _scene(drawer=0.09))
    ml, mr = get_task("move_slider_left"), get_task("move_slider_right")
    assert ml.success(_scene(slider=0.0), _scene(slider=0.151)) and not ml.success(
        _scene(slider=0.0), _scene(slider=0.149)
    )
    assert mr.success(_scene(slider=0.28), _scene(slider=0.12)) and not mr.success(
        _scene(slider=0.28), _scene(slider=0.14)
    )
    lb = get_task("turn_on_lightbulb")
    assert lb.success(_scene(lightbulb=0), _scene(lightbulb=1))
    assert not lb.success(_scene(lightbulb=1), _scene(lightbulb=1))  # must toggle since the start
    assert get_task("turn_off_led").success(_scene(led=1), _scene(led=0))


def test_push_rule_and_feasibility():
    sl = S.BLOCK_SLICES["red"]
    start = _scene()
    start[sl] = [0.2, -0.1, 0.46, 0, 0, 0]
    left = start.copy()
    left[sl.start] -= 0.11
    lifted = left.copy()
    lifted[sl.start + 2] += 0.05
    assert get_task("push_red_block_left").success(start, left)
    assert not get_task("push_red_block_right").success(start, left)
    assert not get_task("push_red_block_left").success(start, lifted)
    assert get_task("open_drawer").feasible(_scene(drawer=0.02))
    assert not get_task("open_drawer").feasible(_scene(drawer=0.12))
    assert not get_task("move_slider_left").feasible(_scene(slider=0.2))
    assert get_task("turn_on_led").feasible(_scene(led=0)) and not get_task("turn_on_led").feasible(
        _scene(led=1)
    )


def _done_by(rule, geo, fraction: float):
    """(start, after): a feasible start state for ``rule`` in ``geo`` and the state after ``fraction`` of the
    change the rule asks for (> 1: done, < 1: short of it, < 0: the other way)."""
    start = np.zeros(S.SCENE_OBS_DIM)
    start[S.BLOCK_SLICES["red"]] = (0.2, -0.1, 0.46, 0.0, 0.0, 0.3)
    if isinstance(rule, DoorRule):
        start[rule.index] = sum(rule.start) / 2
        after = start.copy()
        after[rule.index] += fraction * rule.threshold
    elif isinstance(rule, LightRule):
        start[rule.index] = rule.frm
        after = start.copy()
        after[rule.index] = rule.to if fraction >= 1 else rule.frm
    else:
        areas = geo.push_start_areas[rule.side] if isinstance(rule, PushRule) else geo.block_areas["table"]
        start[rule.sl.start : rule.sl.start + 2] = [sum(r) / 2 for r in areas]
        start[rule.sl.start + 2] = 0.46
        after = start.copy()
        if isinstance(rule, PushRule):
            after[rule.sl.start] += fraction * rule.direction * PUSH_DISTANCE
        elif isinstance(rule, RotateRule):
            after[rule.sl.start + 5] += fraction * rule.direction * math.radians(ROTATE_DEGREES)
        else:
            after[rule.sl.start + 2] += fraction * LIFT_HEIGHT
    return start, after


STATE_RULE_TASKS = tuple(n for n in ALL_TASKS if get_task(n).rule.state_based)


@pytest.mark.parametrize("name", STATE_RULE_TASKS)
@pytest.mark.parametrize("geometry", sorted(GEOMETRIES))
def test_each_rule_succeeds_on_a_state_built_to_satisfy_it(name, geometry):
    task, geo = get_task(name), GEOMETRIES[geometry]
    start, done = _done_by(task.rule, geo, 1.1)
    assert task.feasible(start, geometry) and not task.success(start, start)
    assert task.success(start, done)
    _, short = _done_by(task.rule, geo, 0.9)
    _, backwards = _done_by(task.rule, geo, -1.1)
    assert not task.success(start, short) and not task.success(start, backwards)
    assert task.success_batch(np.stack([start] * 4), np.stack([done, short, backwards, start])).tolist() == [
        True,
        False,
        False,
        False,
    ]
    if isinstance(task.rule, PushRule):  # a lifted block was not pushed
        done[task.rule.sl.start + 2] += 0.05
        assert not task.success(start, done)


def test_rule_kinds_of_the_registry():
    assert set(TARGET_TASKS) <= set(STATE_RULE_TASKS)
    for name in PLAY_TASKS:
        assert isinstance(get_task(name).rule, (DoorRule, LightRule, PushRule)), name
    kinds = {get_task(n).rule.kind for n in ALL_TASKS}
    assert kinds == {"door", "light", "push", "rotate", "lift", "contact"}
    assert isinstance(get_task("lift_red_block_table").rule, LiftRule)
    for name in set(ALL_TASKS) - set(STATE_RULE_TASKS):
        task = get_task(name)
        assert isinstance(task.rule, ContactRule) and task.feasible(np.zeros(S.SCENE_OBS_DIM))
        with pytest.raises(ValueError, match=f"task {name!r} has no state-based success rule"):
            task.success(np.zeros(S.SCENE_OBS_DIM), np.zeros(S.SCENE_OBS_DIM))


def test_reward_formulas_by_hand():
    # R_c for open_drawer: effector at the handle (distance 0), drawer moved by +0.01 -> 1 + 50 * 0.01
    t = get_task("open_drawer")
    prev, now = _scene(drawer=0.05), _scene(drawer=0.06)
    g = t.reward.goal_pose(now)
    assert np.allclose(g[:3], S.contact_point(S.DRAWER_HANDLE, 0.06), atol=1e-6)
    r = reward_np(task_index("open_drawer"), g, now, prev)
    assert r == pytest.approx(1.0 + BETA_C * 0.01, abs=1e-4)
    # moving the drawer the wrong way is penalised; orientation off by 0.2 rad in yaw costs 0.5 * 0.2
    off = t.reward.goal_pose(prev)
    off[5] += 0.2
    assert reward_np(task_index("open_drawer"), off, prev, now) == pytest.approx(
        1.0 - 0.1 - BETA_C * 0.01, abs=1e-4
    )
    # R_b for turn_on_led: 1 m away in x, LED on -> 1 - 1 + 10
    t = get_task("turn_on_led")
    s = _scene(led=1)
    p = t.reward.goal_pose(s)
    p[0] += 1.0
    assert reward_np(task_index("turn_on_led"), p, s, _scene(led=0)) == pytest.approx(BETA_B, abs=1e-4)
    # the gripper width has weight 0 and roll wraps around +-pi
    q = t.reward.goal_pose(s)
    q[6] += 0.08
    q[3] = -math.pi + 0.01 if q[3] > 0 else math.pi - 0.01
    wrap = abs(((q[3] - t.reward.goal_pose(s)[3]) + math.pi) % (2 * math.pi) - math.pi)
    assert reward_np(task_index("turn_on_led"), q, s, s) == pytest.approx(
        1.0 - F_S[3] * wrap + BETA_B, abs=1e-4
    )


def test_numpy_and_torch_agree_on_mixed_batches():
    rng = np.random.default_rng(0)
    n = 512
    tid = rng.integers(0, len(ALL_TASKS), size=(n,))
    proprio = (rng.normal(size=(n, 7)) * [0.3, 0.3, 0.3, 3, 3, 3, 0.04]).astype(np.float32)
    scene = rng.uniform(0, 0.3, size=(n, 24)).astype(np.float32)
    prev = scene + rng.normal(scale=0.01, size=(n, 24)).astype(np.float32)
    scene[:, [S.LED, S.LIGHTBULB]] = rng.integers(0, 2, size=(n, 2))
    a = reward_np(tid, proprio, scene, prev)
    b = reward_torch(
        torch.as_tensor(tid), torch.as_tensor(proprio), torch.as_tensor(scene), torch.as_tensor(prev)
    ).numpy()
    assert a.shape == (n,) and np.isfinite(a).all()
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # batched over a time axis too
    a2 = reward_np(
        tid[:, None].repeat(3, 1),
        proprio[:, None].repeat(3, 1),
        scene[:, None].repeat(3, 1),
        prev[:, None].repeat(3, 1),
    )
    np.testing.assert_allclose(a2[:, 0], a, rtol=1e-6)
    assert task_ids(["turn_on_led", 3]).tolist() == [task_index("turn_on_led"), 3]


def test_reward_shape_errors():
    with pytest.raises(ValueError, match="proprio"):
        reward_np(0, np.zeros((2, 6)), np.zeros((2, 24)), np.zeros((2, 24)))
