"""Tests for common.envs: the kinematic environment, its specs and the scripted experts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common.envs import KinematicSpec, KinematicVecEnv, custom_spec_from_demos
from learner.data.task import scripted_task, spec_by_name
from learner.data.tasks import scripted
from learner.data.tasks.circle import MODE_NAMES as CIRCLE_MODE_NAMES
from learner.data.tasks.circle import spec as circle_spec
from learner.data.tasks.traffic import MODE_NAMES as TRAFFIC_MODE_NAMES
from learner.data.tasks.traffic import spec as traffic_spec


def Expert(name: str, mode: int, n: int) -> scripted.Expert:
    return scripted.Expert(scripted_task(name), mode, n)


def expert_actions(name: str, mode: int, positions, phase=None):
    return scripted.expert_actions(scripted_task(name), mode, positions, phase)


def quiet(spec: KinematicSpec, **changes) -> KinematicSpec:
    """The same spec with no noise (plus any other field changes)."""
    return dataclasses.replace(spec, step_noise=0.0, start_noise=0.0, **changes)


def run_expert(name: str, mode: int, n: int, seed: int):
    """Roll out n experts; returns (positions list per env incl. p0 and final point)."""
    spec = spec_by_name(name)
    env = KinematicVecEnv(spec, n, np.random.default_rng(seed))
    expert = Expert(name, mode, n)
    pos = [env.position]
    end = np.zeros(n, dtype=int)
    for t in range(spec.max_steps):
        _, done = env.step(expert(env.position))
        pos.append(env.position)
        end[done & (end == 0)] = t + 1
        if np.all(end > 0):
            break
    stacked = np.stack(pos, axis=1)  # (n, T+1, 2)
    return [stacked[k, : end[k] + 1] for k in range(n)]


# ---------------------------------------------------------------------------------------------
# specs
# ---------------------------------------------------------------------------------------------


def test_builtin_spec_numbers():
    c = circle_spec()
    assert (c.name, c.dim, c.history, c.max_steps, c.action_rule) == ("circle", 2, 5, 256, "direction")
    assert (c.speed, c.step_noise, c.start_noise) == (0.02, 0.0005, 0.01)
    assert c.start_center == (0.0, 0.0) and c.low == (-1.0, -1.0) and c.high == (1.0, 1.0)
    t = traffic_spec()
    assert (t.name, t.dim, t.history, t.max_steps, t.action_rule) == ("traffic", 2, 5, 80, "direction")
    assert (t.speed, t.step_noise, t.start_noise) == (0.02, 0.001, 0.008)
    assert t.start_center == (0.0, 0.0) and t.low == (-1.0, -0.5) and t.high == (1.0, 0.5)
    assert c.obs_dim == 10 and c.act_dim == 2
    assert spec_by_name("circle") == c and spec_by_name("traffic") == t
    assert hash(spec_by_name("circle")) == hash(c)
    assert c != t


def test_spec_by_name_unknown_lists_allowed():
    with pytest.raises(ValueError, match="no scripted experts"):
        spec_by_name("motion")
    with pytest.raises(ValueError, match="circle, traffic"):
        spec_by_name("no-such-task")


@pytest.mark.parametrize(
    "change, field",
    [
        ({"dim": 0}, "dim"),
        ({"history": 0}, "history"),
        ({"max_steps": 0}, "max_steps"),
        ({"max_steps": 2.5}, "max_steps"),
        ({"action_rule": "teleport"}, "action_rule"),
        ({"speed": -0.1}, "speed"),
        ({"speed": float("nan")}, "speed"),
        ({"max_action": 0.0}, "max_action"),
        ({"step_noise": -1.0}, "step_noise"),
        ({"start_noise": -1.0}, "start_noise"),
        ({"start_center": (0.0,)}, "start_center"),
        ({"start_center": (5.0, 0.0)}, "start_center"),
        ({"low": (2.0, -1.0)}, "high"),
        ({"name": ""}, "name"),
        ({"start_points": np.zeros((3, 3))}, "start_points"),
        ({"start_points": np.array([[0.0, 0.0], [1.5, 0.0]])}, "start_points"),
    ],
)
def test_spec_validation_names_field_and_value(change, field):
    with pytest.raises(ValueError) as info:
        dataclasses.replace(circle_spec(), **change)
    msg = str(info.value)
    assert f"KinematicSpec.{field}" in msg


def test_spec_is_frozen_and_keyword_only():
    spec = circle_spec()
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.speed = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        KinematicSpec("circle", 2)  # type: ignore[misc]


def test_effective_action_rules():
    spec = circle_spec()
    a = np.array([[3.0, 4.0], [0.0, 0.0], [1e-9, -1e-9], [0.0, -2.0]])
    np.testing.assert_allclose(
        spec.effective_action(a), [[0.6, 0.8], [1.0, 0.0], [1.0, 0.0], [0.0, -1.0]]
    )
    # arbitrary leading dims
    assert spec.effective_action(np.ones((4, 3, 2))).shape == (4, 3, 2)
    disp = quiet(spec, action_rule="displacement", max_action=0.05)
    np.testing.assert_allclose(disp.effective_action([[0.1, -0.2], [0.01, 0.0]]), [[0.05, -0.05], [0.01, 0.0]])
    with pytest.raises(ValueError):
        spec.effective_action(np.ones((2, 3)))


# ---------------------------------------------------------------------------------------------
# environment
# ---------------------------------------------------------------------------------------------


def test_direction_step_has_speed_length_and_normalizes():
    spec = quiet(circle_spec())
    env = KinematicVecEnv(spec, 3, np.random.default_rng(0))
    np.testing.assert_array_equal(env.position, 0.0)
    env.step(np.array([[30.0, 40.0], [0.0, 0.0], [0.0, -7.0]]))
    np.testing.assert_allclose(env.position, [[0.012, 0.016], [0.02, 0.0], [0.0, -0.02]], atol=1e-15)
    np.testing.assert_array_equal(env.steps, [1, 1, 1])


def test_displacement_rule_clips_per_axis():
    spec = quiet(circle_spec(), action_rule="displacement", max_action=0.03)
    env = KinematicVecEnv(spec, 2, np.random.default_rng(0))
    env.step(np.array([[0.1, -0.01], [-0.5, 0.02]]))
    np.testing.assert_allclose(env.position, [[0.03, -0.01], [-0.03, 0.02]])


def test_noise_statistics():
    spec = circle_spec()
    env = KinematicVecEnv(spec, 4000, np.random.default_rng(1))
    p0 = env.position
    assert abs(p0.std() - 0.01) < 0.001 and abs(p0.mean()) < 0.001
    env.step(np.tile([1.0, 0.0], (4000, 1)))
    delta = env.position - p0
    assert abs(delta[:, 0].mean() - 0.02) < 1e-4
    assert abs(delta[:, 1].std() - 0.0005) < 5e-5


def test_history_layout_after_two_steps():
    spec = quiet(circle_spec(), history=3)
    env = KinematicVecEnv(spec, 2, np.random.default_rng(0))
    obs0 = env.reset(starts=np.array([[0.1, 0.2], [-0.3, 0.0]]))
    np.testing.assert_allclose(obs0, [[0.1, 0.2] * 3, [-0.3, 0.0] * 3], rtol=1e-6)
    assert obs0.dtype == np.float32 and obs0.shape == (2, 6)
    env.step(np.array([[1.0, 0.0], [0.0, 1.0]]))
    obs2, done = env.step(np.array([[0.0, 1.0], [0.0, 1.0]]))
    expected = np.array(
        [
            [0.1, 0.2, 0.12, 0.2, 0.12, 0.22],
            [-0.3, 0.0, -0.3, 0.02, -0.3, 0.04],
        ],
        dtype=np.float32,
    )
    np.testing.assert_allclose(obs2, expected, rtol=1e-6)
    assert obs2.dtype == np.float32
    assert not done.any()


def test_done_on_bounds_per_axis_and_on_max_steps():
    spec = quiet(traffic_spec(), max_steps=3)
    env = KinematicVecEnv(spec, 4, np.random.default_rng(0))
    # y bound is 0.5, x bound 1: put env 0 just below y=0.5, env 1 just below x=1, env 2 near -x
    env.reset(starts=np.array([[0.0, 0.49], [0.99, 0.0], [-0.985, 0.0], [0.0, 0.0]]))
    _, done = env.step(np.array([[0.0, 1.0], [1.0, 0.0], [-1.0, 0.0], [1.0, 0.0]]))
    np.testing.assert_array_equal(done, [True, True, True, False])
    # landing exactly on a bound counts as out (p >= high, p <= low); 0.25 steps are exact
    exact = KinematicVecEnv(
        quiet(traffic_spec(), action_rule="displacement", max_action=0.25), 3, np.random.default_rng(0)
    )
    exact.reset(starts=np.array([[0.0, 0.25], [-0.75, 0.0], [0.5, 0.0]]))
    _, done = exact.step(np.array([[0.0, 0.25], [-0.25, 0.0], [0.25, 0.0]]))
    assert exact.position[0, 1] == 0.5 and exact.position[1, 0] == -1.0
    np.testing.assert_array_equal(done, [True, True, False])
    env.reset()
    for t in range(3):
        _, done = env.step(np.tile([1.0, 0.0], (4, 1)))
        assert done.all() == (t == 2)
    np.testing.assert_array_equal(env.steps, [3, 3, 3, 3])


def test_step_does_not_reset_and_reset_mask_only_touches_masked():
    spec = quiet(circle_spec())
    env = KinematicVecEnv(spec, 3, np.random.default_rng(0))
    for _ in range(2):
        env.step(np.tile([1.0, 0.0], (3, 1)))
    before = env.position
    mask = np.array([False, True, False])
    obs = env.reset(mask=mask, starts=np.array([[0.5, -0.5]]))
    after = env.position
    np.testing.assert_allclose(after[[0, 2]], before[[0, 2]])
    np.testing.assert_allclose(after[1], [0.5, -0.5])
    np.testing.assert_array_equal(env.steps, [2, 0, 2])
    np.testing.assert_allclose(obs[1], [0.5, -0.5] * 5, rtol=1e-6)
    np.testing.assert_allclose(obs[0, -2:], before[0], rtol=1e-6)
    # noisy reset of a mask draws fresh starts only there
    noisy = KinematicVecEnv(circle_spec(), 3, np.random.default_rng(5))
    p = noisy.position
    noisy.reset(mask=np.array([True, False, False]))
    q = noisy.position
    assert not np.allclose(q[0], p[0])
    np.testing.assert_array_equal(q[1:], p[1:])
    with pytest.raises(ValueError):
        env.reset(mask=mask, starts=np.zeros((2, 2)))
    with pytest.raises(ValueError):
        env.reset(mask=np.array([1, 0, 1]))
    with pytest.raises(ValueError):
        env.step(np.zeros((2, 2)))


def test_custom_start_points_are_used():
    spec = KinematicSpec(
        name="custom", dim=1, history=2, max_steps=4, action_rule="displacement", speed=1.0,
        max_action=0.5, step_noise=0.0, start_noise=0.0, start_center=(0.0,), low=(-1.0,), high=(3.0,),
        start_points=np.array([[0.25], [2.0]]),
    )
    env = KinematicVecEnv(spec, 200, np.random.default_rng(3))
    values = set(np.round(env.position[:, 0], 6))
    assert values == {0.25, 2.0}


# ---------------------------------------------------------------------------------------------
# experts
# ---------------------------------------------------------------------------------------------


def test_mode_name_constants():
    assert TRAFFIC_MODE_NAMES == ("forward", "left", "right")
    assert len(CIRCLE_MODE_NAMES) == 3


def test_circle_expert_action_hand_computed():
    # mode 0: centre (0, 0.1), r = 0.1, ccw; from the origin the chord target lies at angle
    # -pi/2 + theta about the centre.
    theta = 2 * math.asin(0.01 / 0.2)
    target = np.array([0.1 * math.cos(-math.pi / 2 + theta), 0.1 + 0.1 * math.sin(-math.pi / 2 + theta)])
    a, _ = expert_actions("circle", 0, np.zeros((1, 2)))
    np.testing.assert_allclose(a[0], target / np.linalg.norm(target), atol=1e-12)
    # all three start at the origin heading +x
    for mode in range(3):
        a, _ = expert_actions("circle", mode, np.zeros((1, 2)))
        assert a[0, 0] > 0.99
    # clockwise mode dips downwards, ccw modes upwards
    assert expert_actions("circle", 2, np.zeros((1, 2)))[0][0, 1] < 0
    assert expert_actions("circle", 1, np.zeros((1, 2)))[0][0, 1] > 0
    # a point off the circle is pulled back towards it
    a, _ = expert_actions("circle", 1, np.array([[0.0, -0.2]]))  # outside, below the circle
    assert a[0, 1] > 0


@pytest.mark.parametrize(
    "mode, center, radius, sign",
    [(0, (0.0, 0.1), 0.1, 1.0), (1, (0.0, 0.4), 0.4, 1.0), (2, (0.0, -0.3), 0.3, -1.0)],
)
def test_circle_expert_trajectories(mode, center, radius, sign):
    trajs = run_expert("circle", mode, 32, seed=mode)
    for p in trajs:
        assert p.shape == (257, 2)
        assert np.all(np.abs(p) < 1.0)
        dist = np.linalg.norm(p - np.array(center), axis=1)
        assert np.mean(np.abs(dist - radius)) < 0.25 * radius
        d = np.diff(p, axis=0)
        cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
        # single steps zigzag about the circle (a 0.02 step overshoots the 0.01 chord target),
        # but the turning direction on average is the mode's
        assert np.sign(np.mean(cross)) == sign
        # and the swept angle about the centre is about (path length / radius), signed
        rel = p - np.array(center)
        swept = np.sum(np.diff(np.unwrap(np.arctan2(rel[:, 1], rel[:, 0]))))
        assert sign * swept == pytest.approx(256 * 0.02 / radius, rel=0.1)


def test_traffic_experts():
    fwd = run_expert("traffic", 0, 32, seed=0)
    left = run_expert("traffic", 1, 32, seed=1)
    right = run_expert("traffic", 2, 32, seed=2)
    for group in (fwd, left, right):
        for p in group:
            assert len(p) <= 81
            dx = np.diff(p[:, 0])
            assert np.mean(dx > 0) > 0.9 and np.all(dx[-5:] > 0)  # x increasing
    for p in fwd:
        assert p[-1, 0] >= 1.0 and np.max(np.abs(p[:, 1])) < 0.1
    for p in left:
        assert p[-1, 1] >= 0.3 and p[-1, 0] > 0.3
        assert np.all(p[:, 1] > -0.1)
    for p in right:
        assert p[-1, 1] <= -0.3 and p[-1, 0] > 0.3
        assert np.all(p[:, 1] < 0.1)
    mean_left = np.mean([p[-1] for p in left], axis=0)
    mean_right = np.mean([p[-1] for p in right], axis=0)
    np.testing.assert_allclose(mean_left * [1, -1], mean_right, atol=0.02)


def test_traffic_phases_only_move_forward():
    pts = np.array([[0.1, 0.0], [0.2, 0.0], [0.2, 0.35], [0.1, 0.0]])
    a, phase = expert_actions("traffic", 1, pts, np.array([0, 0, 1, 2]))
    np.testing.assert_array_equal(phase, [0, 1, 2, 2])
    np.testing.assert_allclose(a[0], [1.0, 0.0])
    goal = np.array([0.6, 0.6]) - pts[3]
    np.testing.assert_allclose(a[3], goal / np.linalg.norm(goal))
    # right expert is the mirror image
    b, phase_r = expert_actions("traffic", 2, pts * [1, -1], np.array([0, 0, 1, 2]))
    np.testing.assert_array_equal(phase_r, phase)
    np.testing.assert_allclose(b, a * [1, -1])
    # Expert keeps the phase between calls and reset(mask) restarts it
    ex = Expert("traffic", 1, 2)
    ex(np.array([[0.2, 0.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(ex.phase, [1, 0])
    ex(np.array([[0.0, 0.0], [0.0, 0.0]]))  # back left of 0.16: still turning
    np.testing.assert_array_equal(ex.phase, [1, 0])
    ex.reset(np.array([True, False]))
    np.testing.assert_array_equal(ex.phase, [0, 0])


def test_expert_bad_arguments():
    with pytest.raises(ValueError):
        expert_actions("circle", 3, np.zeros((1, 2)))
    with pytest.raises(ValueError):
        expert_actions("custom", 0, np.zeros((1, 2)))
    with pytest.raises(ValueError):
        expert_actions("traffic", 0, np.zeros((1, 3)))


# ---------------------------------------------------------------------------------------------
# custom spec
# ---------------------------------------------------------------------------------------------


def test_custom_spec_from_demos():
    from common.demos import ExpertSet

    a = np.array([[0.0, 1.0, 5.0], [0.5, 1.0, 5.0], [1.0, 1.0, 5.0]])
    b = np.array([[2.0, 1.0, 5.0], [1.8, 1.0, 5.0], [1.0, 1.0, 5.0], [0.7, 1.0, 5.0]])
    es = ExpertSet(positions=(a, b), actions=None, modes=None, mode_names=None, env="custom", source="t")
    spec = custom_spec_from_demos(es, margin=0.1)
    assert spec.name == "custom" and spec.dim == 3 and spec.action_rule == "displacement"
    np.testing.assert_allclose(spec.low, [-0.2, 0.9, 4.9])
    np.testing.assert_allclose(spec.high, [2.2, 1.1, 5.1])
    np.testing.assert_allclose(spec.start_points, [[0.0, 1.0, 5.0], [2.0, 1.0, 5.0]])
    assert spec.max_action == pytest.approx(1.6)  # largest |step| is 0.8
    assert spec.max_steps == 3
    assert spec.step_noise == 0.0 and spec.start_noise == 0.0
    assert all(np.all(np.asarray(spec.low) < p.min(0)) and np.all(p.max(0) < np.asarray(spec.high)) for p in (a, b))
    assert custom_spec_from_demos(es, horizon=10).max_steps == 10
    # replaying the demo displacements from the first point reproduces the demo
    env = KinematicVecEnv(spec, 1, np.random.default_rng(0))
    env.reset(starts=b[:1])
    for t in range(3):
        _, done = env.step(b[t + 1 : t + 2] - b[t : t + 1])
    np.testing.assert_allclose(env.position[0], b[-1])
    assert done[0]
    with pytest.raises(ValueError):
        custom_spec_from_demos(es, margin=0.0)
    with pytest.raises(ValueError):
        custom_spec_from_demos(es, horizon=0)
