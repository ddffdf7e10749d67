"""highway-styles: the fast observation against highway-env's own, the style experts, the
statistics and the judge against hand-computed values, and the task end to end on a tiny budget."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env")
pytest.importorskip("minari")

import gymnasium  # noqa: E402

from learner.data import highway  # noqa: E402
from learner.data.tasks import highway_styles as task  # noqa: E402
from learner.tools.cli import main  # noqa: E402

TINY = ["--runtime", "inline", "--metrics-port", "-1", "--set", "horizon=16", "--set", "compile=off",
        "--set", "actors=2", "--set", "minibatch=16", "--set", "disc_minibatch=16", "--set", "sia_pairs=4",
        "--set", "vae_windows=4", "--set", "mmd_windows=8", "--set", "demos_per_mode=4",
        "--set", "eval_trajectories=9"]


@pytest.fixture(autouse=True)
def _datasets(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))


def _stock_env():
    import highway_env  # noqa: F401
    return gymnasium.make("highway-v0", max_episode_steps=highway.MAX_STEPS, **highway.env_kwargs())


def test_the_registered_id_is_the_one_the_task_names():
    import common.highway as fast
    assert fast.ENV_ID == highway.ENV_ID and highway.ENV_ID in gymnasium.registry


def test_fast_observation_equals_the_stock_one_bit_for_bit():
    """Same seeds, same actions (the expert's, then random ones that crash or leave the road):
    every observation, reward and flag of the fast environment equals stock highway-v0's."""
    fast, stock = highway.make_env(), _stock_env()
    rng = np.random.default_rng(0)
    steps = 0
    try:
        for ep in range(6):
            expert = highway.StyleExpert(highway.STYLES[ep % 3]) if ep < 3 else None
            of, _ = fast.reset(seed=100 + ep)
            os_, _ = stock.reset(seed=100 + ep)
            assert of.dtype == os_.dtype == np.float32 and np.array_equal(of, os_)
            if expert is not None:
                expert.reset(fast)
            while True:
                a = expert(fast) if expert is not None else rng.uniform(-1, 1, 2)
                a = a.astype(np.float32)
                rf, rs = fast.step(a), stock.step(a)
                steps += 1
                assert np.array_equal(rf[0], rs[0]), (ep, steps)
                assert rf[1:4] == rs[1:4]
                if rf[2] or rf[3]:
                    break
    finally:
        fast.close()
        stock.close()
    assert steps > 100


def test_recorded_actions_replayed_open_loop_in_stock_highway_give_the_same_episode():
    """The expert draws no random numbers and the ego stays a plain Vehicle, so its recorded
    actions, replayed from the reset seed in a stock environment, give the same observations."""
    _assert_replays_open_loop(highway.record(2, seed=5))


def _assert_replays_open_loop(episodes) -> None:
    """Each episode's recorded actions, replayed from its reset seed in a stock environment, give
    its recorded observations exactly."""
    env = _stock_env()
    try:
        for ep in episodes:
            obs, _ = env.reset(seed=ep.seed)
            got = [obs]
            for a in ep.actions:
                obs, *_ = env.step(a.astype(np.float32))
                got.append(obs)
            assert np.array_equal(np.stack(got).astype(np.float64), ep.observations), ep.mode
    finally:
        env.close()


def test_a_jittered_expert_replays_open_loop_and_steers_back_to_its_lane():
    """With steering jitter the executed (recorded) action still replays the episode exactly; the
    same seed gives the same jitter; the cautious ego leaves its lane's centre and is steered
    back without a lane change, where the clean expert never moves sideways."""
    clean = highway.record(2, seed=5, styles=highway.STYLES[2:])
    jit = highway.record(2, seed=5, styles=highway.STYLES[2:], steer_noise=0.1)
    again = highway.record(2, seed=5, styles=highway.STYLES[2:], steer_noise=0.1)
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(jit, again))
    _assert_replays_open_loop(jit)
    for c, j in zip(clean, jit):
        assert c.seed == j.seed and not j.crashed and j.length == highway.MAX_STEPS
        y_c = c.observations[:, 0, 1] * highway.Y_RANGE
        y_j = j.observations[:, 0, 1] * highway.Y_RANGE
        off = np.abs(y_j - highway.LANE_WIDTH * np.rint(y_j / highway.LANE_WIDTH))
        assert np.all(y_c == y_c[0])                      # the clean cautious expert: no sideways move
        assert 0.05 < off.mean() < 1.0 and off.max() < highway.LANE_WIDTH / 2
        assert highway.episode_stats(j.observations.reshape(j.length + 1, -1))[1] == 0
        # the steering differs from the clean run's by about the jitter, and the mean comes back
        assert 0.05 < np.std(j.actions[:, 1] - c.actions[:, 1]) < 0.3
    with pytest.raises(ValueError, match="steer_noise"):
        highway.record(1, seed=5, steer_noise=-0.1)
    # the task's experts: its own first (no jitter, the source as before), the jittered one by name
    assert task.EXPERTS == ("idm-mobil", "idm-mobil-jitter")
    assert task.STEER_NOISE[task.EXPERTS[0]] == 0.0
    from common.config import ConfigError
    with pytest.raises(ConfigError, match="idm-mobil, idm-mobil-jitter"):
        task.record_episodes(1, 5, expert="idm")


def test_the_three_experts_drive_three_separable_styles():
    eps = highway.record(6, seed=1)
    assert [e.mode for e in eps] == [0] * 6 + [1] * 6 + [2] * 6
    assert all(e.length == highway.MAX_STEPS and not e.crashed for e in eps)
    stats = np.array([highway.episode_stats(e.observations.reshape(e.length + 1, -1)) for e in eps])
    speed = [stats[6 * m:6 * m + 6, 0].mean() for m in range(3)]
    assert speed[0] > speed[1] + 2 > speed[2] + 4          # aggressive > polite > cautious
    assert 17 < speed[2] < 20                               # cautious aims for 18 m/s from a 25 m/s start
    assert np.all(stats[12:, 1] == 0)                       # the cautious expert never changes lane
    hw = [np.nanmean(stats[6 * m:6 * m + 6, 2]) for m in range(3)]
    assert hw[0] + 0.5 < hw[2]          # aggressive follows closer than cautious (sd ~0.5-1 s a style)
    for e in eps:
        assert np.all(np.abs(e.actions) <= 1)


def _obs(ego, others=()):
    """Flat observations (T + 1, 20) from the ego's (x, y, vx, vy) in metres and m/s per step and
    other cars' relative (dx, dy, dvx, dvy) per step (a list per step), normalised as highway-env does."""
    T1 = len(ego)
    o = np.zeros((T1, highway.OBSERVED, 4))
    scale = np.array([highway.X_RANGE, highway.Y_RANGE, highway.V_RANGE, highway.V_RANGE])
    for t in range(T1):
        o[t, 0] = np.asarray(ego[t]) / scale
        for j, v in enumerate(others[t] if others else ()):
            o[t, 1 + j] = np.asarray(v) / scale
    return o.reshape(T1, -1)


def test_episode_statistics_against_hand_values():
    # ego at 20 m/s, then 30 m/s; lanes 0, 0, 1, 1, 0 (y = 0, 1, 4.2, 4, 0.5): two lane changes
    ego = [(0, 0, 20, 0), (4, 1, 20, 0), (8, 4.2, 30, 0), (14, 4, 30, 0), (20, 0.5, 30, 0)]
    others = [[(40, 0.5, 0, 0)],                        # ahead in lane: gap 40 m at 20 m/s -> 2 s
              [(30, 5.0, 0, 0), (60, 1.0, 0, 0)],       # the first is a lane away; 60 m at 20 -> 3 s
              [(-10, 0, 0, 0)],                         # behind: no headway at this step
              [(45, -1.0, 0, 0), (90, 0.0, 0, 0)],      # nearest ahead in lane: 45 m at 30 -> 1.5 s
              []]
    s = highway.episode_stats(_obs(ego, others))
    assert s[0] == pytest.approx((20 + 20 + 30 + 30 + 30) / 5)
    assert s[1] == 2
    assert s[2] == pytest.approx((2 + 3 + 1.5) / 3)
    none_ahead = highway.episode_stats(_obs(ego))
    assert math.isnan(none_ahead[2])


def test_the_encoder_hides_where_the_car_is_across_and_along_the_road():
    from common.config import TrainConfig, parse_columns
    from common.expert_arrays import build_expert_arrays
    from learner.algo.state import build_nets
    from learner.data.task import load_task
    per, y = len(highway.FEATURES), highway.FEATURES.index("y")
    where = {highway.FEATURES.index("x")} | {car * per + y for car in range(highway.OBSERVED)}
    lanes = set(range(highway.OBSERVED * per + 3, highway.OBSERVED * per + 9))
    where |= lanes                                                # and the lanes beside, which tell the lane
    cfg = TrainConfig.from_mapping({"env": "highway-styles", "demos_per_mode": 1, "eval_trajectories": 3})
    assert set(parse_columns(cfg.encoder_hide)) == where          # ego x, y; every other car's relative y
    t = load_task(cfg, None, log=lambda m: None)
    expert = build_expert_arrays(t.train, window=cfg.window, history=t.spec.history)
    mask = build_nets(cfg, t.spec, expert).encoder.obs_mask
    assert {int(c) for c in np.flatnonzero(mask.numpy() == 0)} == where
    assert mask.numel() == highway.OBSERVED * per + 9      # the car ahead, seen (leader_features); lane_features


def test_positions_are_dead_reckoned_from_the_observed_speed():
    ego = [(0, 0, 20, 0), (4, 1, 25, 0), (9, 4, 10, 0)]
    p = highway.positions(_obs(ego))
    np.testing.assert_allclose(p, [[0, 0], [20 / 5, 1], [20 / 5 + 25 / 5, 4]], atol=1e-12)


class _Held:
    def __init__(self, observations, modes):
        self.observations = tuple(observations)
        self.modes = np.asarray(modes)
        self.num_trajectories = len(self.observations)


def _steady(speed, lane_y=0.0, gap=None, T=10):
    ego = [(speed * t / 5, lane_y, speed, 0) for t in range(T + 1)]
    others = [[(gap, 0, 0, 0)] if gap else [] for _ in range(T + 1)]
    return _obs(ego, others)


def test_the_judge_labels_by_the_nearest_style_and_checks_the_ranges():
    """Held-out styles: A at 28-32 m/s with a 40 m gap, B at 18-22 m/s with a 60 m gap. A rollout
    at 30 m/s with the A gap is A and precise; at 25 m/s it is nearer A (by A's own spread) but
    outside A's range; one at 20 m/s that ended early (a crash) is B and not precise."""
    held = _Held([_steady(v, gap=40) for v in (28, 29, 30, 31, 32)] +
                 [_steady(v, gap=60) for v in (18, 19, 20, 21, 22)], [0] * 5 + [1] * 5)
    j = task.judge([_steady(30, gap=40), _steady(26, gap=40), _steady(20, gap=60)], [False, False, True], held)
    assert j.labels.tolist() == [0, 0, 1]
    assert j.precise.tolist() == [True, False, False]
    assert j.success.tolist() == [True, True, False]
    assert j.extra["crash_rate"] == pytest.approx(1 / 3)
    # by hand: per statistic (speed, lane changes, headway) of style A, mean and sd floored at
    # max(0.1 x the sd over all ten, the absolute minimum); lane changes are 0 everywhere
    va, vall = np.array([28, 29, 30, 31, 32.0]), np.array([28, 29, 30, 31, 32, 18, 19, 20, 21, 22.0])
    hall = np.concatenate([40 / va, 60 / vall[5:]])
    sd_speed = max(va.std(), 0.1 * vall.std(), 0.1)
    sd_head = max((40 / va).std(), 0.1 * hall.std(), 0.05)
    for k, v in ((0, 30.0), (1, 26.0)):
        want = math.hypot((v - va.mean()) / sd_speed, (40 / v - (40 / va).mean()) / sd_head)
        assert j.distance[k] == pytest.approx(want, rel=1e-9)
    assert j.extra["style_statistics"]["aggressive"]["demonstrations"]["speed"] == pytest.approx(30)


def test_highway_styles_trains_evaluates_and_generates(tmp_path, capsys):
    run = tmp_path / "run"
    # the observation without lane_features: with this seed 0.42 of the tiny run's reconstructions stay on
    # the road to the end (below); with the default one none does (the default is run in a test of its own)
    assert main(["train", "--env", "highway-styles", "--iterations", "2", "--out", str(run), "--set",
                 "lane_features=false", "--set", "encoder_hide=0,1,5,9,13,17", *TINY]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--samples", "6"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["environment"] == highway.LEADER_ENV_ID and res["samples"] == 6     # leader_features
    assert set(res["mode_coverage"]) == {*highway.STYLE_NAMES, "none"}
    assert 0 <= res["precision"] <= 1 and 0 <= res["crash_rate"] <= 1 and res["r_mse"] >= 0
    assert res["success"] == pytest.approx(1 - res["crash_rate"])
    assert res["heldout_label_agreement"] >= 2 / 3
    assert 0 <= res["reconstruction_precision"] <= 1
    # success is the judge's (no crash, no leaving the road) for the data's codes as for the prior's;
    # highway-env reports no info["success"], which read as 0 here before (this seed's tiny run keeps
    # 0.42 of its reconstructions on the road to the end)
    assert 0 < res["reconstruction_success"] <= 1 and 0 < res["success"] <= 1
    ct = res["code_transfer"]      # the held-out codes from fresh resets, judged as the samples are
    assert ct["rollouts"] == 9 and 0 <= ct["precision"] <= 1 and 0 <= ct["crash_rate"] <= 1
    assert len(res["sample_statistics"]) == 6 and "percentiles" in res["precision_rule"]
    assert {"fig_highway_lane_speed.png", "fig_highway_strip.png"} <= set(res["figures"])
    # the expert's own episodes judged as the samples are: recompute from a fresh recording
    ref = res["expert_reference"]
    assert ref["episodes"] == 6 and ref["record_seed"] not in (0, 1000003)
    held = task.record(3, 1000003)            # the run's held-out set (eval_trajectories=9)
    fresh = task.record(2, ref["record_seed"])
    j = task.judge(fresh.observations, np.array([len(o) - 1 < highway.MAX_STEPS for o in fresh.observations]), held)
    assert ref["precision"] == pytest.approx(float(np.mean(j.precise)))
    assert ref["label_agreement"] == pytest.approx(float(np.mean(j.labels == fresh.modes)))
    assert ref["mode_coverage"]["cautious"] == pytest.approx(float(np.mean(j.labels == 2)))
    conf = ref["confusion"]                   # rows: the recorded style; columns: the judged one
    for a, na in enumerate(highway.STYLE_NAMES):
        assert sum(conf[na].values()) == int(np.sum(fresh.modes == a))
        for b, nb in enumerate(highway.STYLE_NAMES):
            assert conf[na][nb] == int(np.sum((fresh.modes == a) & (j.labels == b)))
    assert main(["generate", str(run), "--samples", "3"]) == 0
    info = json.loads(capsys.readouterr().out)
    g = np.load(info["npz"])
    assert g["observations"].shape[0] == 3 and g["observations"].shape[2] == 23
    assert g["positions"].shape[:2] == g["observations"].shape[:2] and g["positions"].shape[2] == 2
    n = int(g["lengths"][0])
    np.testing.assert_allclose(g["positions"][0, : n + 1], highway.positions(g["observations"][0, : n + 1]))
    assert len(info["figures"]) == 2 and all(Path(p).is_file() for p in info["figures"])


def test_recorded_dataset_keeps_the_styles_and_trains_with_demos(tmp_path, capsys):
    assert main(["demos", "--env", "highway-styles", "--per-mode", "3", "--out", "mmgail/hw-v0"]) == 0
    capsys.readouterr()
    from learner.data.minari_io import read_minari
    rec = read_minari("mmgail/hw-v0")
    assert rec.env_id == highway.ENV_ID and rec.modes.tolist() == [0] * 3 + [1] * 3 + [2] * 3
    assert tuple(rec.mode_names) == highway.STYLE_NAMES
    run = tmp_path / "run"
    assert main(["train", "--env", "highway-styles", "--demos", "mmgail/hw-v0", "--iterations", "1",
                 "--out", str(run), "--set", "heldout_fraction=0.34", *TINY]) == 0
    assert 'demos = "mmgail/hw-v0"' in (run / "config.toml").read_text()   # an id stays an id


def test_reproduce_runs_the_comparison_models_on_highway_styles(tmp_path):
    from learner.tools import reproduce as rp
    sets = list(TINY[5::2]) + ["eval_samples=3", "iterations=1", "bc_iterations=3", "cvae_bc_iterations=2",
                               "cvae_bc_trajectories=2", "metrics_port=-1"]
    res = rp.reproduce(env="highway-styles", seeds=1, out=tmp_path / "rep", sets=sets, runtime="inline",
                       address=None, models=("bc", "cvae-bc", "gail"), log=lambda m: None)
    for model in ("bc", "cvae-bc", "gail"):
        s = res["summary"][model]
        assert 0 <= s["precision"] <= 1 and 0 <= s["success"] <= 1 and s["s_mse_x1e3"] > 0, model
    assert (tmp_path / "rep" / "tables.md").is_file()
    ev = json.loads((tmp_path / "rep" / "gail-seed0" / "eval.json").read_text())
    assert 0 <= ev["crash_rate"] <= 1 and set(ev["mode_coverage"]) == {*highway.STYLE_NAMES, "none"}
    assert res["summary"]["gail"]["crash_rate"] == pytest.approx(ev["crash_rate"])
    ref = ev["expert_reference"]                 # the expert's row: the same draw as every run's
    assert res["expert_reference"] == ref
    row = [ln for ln in (tmp_path / "rep" / "tables.md").read_text().splitlines() if ln.startswith("| the task's expert")]
    assert row == [f"| the task's expert ({ref['episodes']} fresh episodes) | {ref['precision']:.2f} | "
                   f"{1 - ref['crash_rate']:.2f} | {min(ref['mode_coverage'].values()):.2f} | {ref['crash_rate']:.2f} |"]


# ---------------------------------------------------------------------------------------------
# leader_features: the car ahead in the ego's lane, appended to the observation
# ---------------------------------------------------------------------------------------------


def _leader_by_hand(flat):
    """The leader features of one flat observation (20,), by a plain loop over the four rows."""
    ego_vx = flat[2] * highway.V_RANGE
    best = None
    for car in range(1, highway.OBSERVED):
        row = flat[4 * car: 4 * car + 4]
        dx, dy, dvx = row[0] * highway.X_RANGE, row[1] * highway.Y_RANGE, row[2] * highway.V_RANGE
        if any(v != 0 for v in row) and dx > 0 and abs(dy) < 2.0 and (best is None or dx < best[0]):
            best = (dx, dvx)
    if best is None:
        return [1.0, 0.0, 1.0]
    headway = min(best[0] / ego_vx / 10.0, 1.0) if ego_vx > 1.0 else 1.0
    return [best[0] / 200.0, -best[1] / 10.0, headway]


def test_leader_features_against_hand_values():
    from common.highway_obs import leader_features
    o = _obs([(0, 0, 20, 0), (0, 4, 20, 0), (0, 0, 0.5, 0), (0, 8, 5, 0)],
             [[(30, 5.0, 0, 0), (60, 1.0, -5, 0)],     # the first is a lane away: 60 m, closing 5 m/s, 3 s
              [(-10, 0, 0, 0), (120, -1.5, 3, 0)],     # behind, then 120 m ahead opening at 3 m/s: 6 s
              [(10, 0, 0, 0)],                         # 0.5 m/s: no headway, the gap still shows
              [(150, 0, 0, 0)]])                       # 150 m at 5 m/s: 30 s, clipped to 10 s
    f = leader_features(o)
    assert f.dtype == np.float32 and f.shape == (4, 3)
    np.testing.assert_allclose(f, [[0.3, 0.5, 0.3], [0.6, -0.3, 0.6], [0.05, 0.0, 1.0], [0.75, 0.0, 1.0]],
                               atol=1e-6)
    np.testing.assert_array_equal(leader_features(_obs([(0, 0, 20, 0)])), [[1.0, 0.0, 1.0]])   # none ahead


def test_leader_features_equal_a_plain_loop_on_random_traffic():
    from common.highway_obs import with_leader_features
    rng = np.random.default_rng(3)
    o = rng.uniform(-0.6, 0.6, (400, 20))
    o[:, 4::4] = rng.uniform(-0.1, 0.6, (400, 4))                 # relative x, mostly ahead
    o[:, 5::4] = rng.uniform(-0.5, 0.5, (400, 4))                 # relative y within two lanes
    gone = rng.random((400, 4)) < 0.2
    for car in range(4):
        o[gone[:, car], 4 * (car + 1): 4 * (car + 2)] = 0.0        # missing cars: zero rows
    out = with_leader_features(o.astype(np.float32))
    assert out.shape == (400, 23) and np.array_equal(out[:, :20], o.astype(np.float32))
    want = np.array([_leader_by_hand(r.astype(np.float32).astype(np.float64)) for r in o])
    np.testing.assert_allclose(out[:, 20:], want, atol=1e-6)
    assert 0.2 < np.mean(want[:, 0] < 1.0) < 1.0                  # both cases occur
    with pytest.raises(ValueError, match="20 columns"):
        with_leader_features(o[:, :16])


def test_the_leader_environment_is_the_fast_one_with_the_features_appended():
    from common.highway_obs import with_leader_features
    fast = highway.make_env()
    lead = gymnasium.make(highway.LEADER_ENV_ID, max_episode_steps=highway.MAX_STEPS, **highway.env_kwargs())
    assert lead.observation_space.shape == (23,)
    rng = np.random.default_rng(1)
    try:
        for ep in range(2):
            expert = highway.StyleExpert(highway.STYLES[ep])
            of, _ = fast.reset(seed=40 + ep)
            ol, _ = lead.reset(seed=40 + ep)
            expert.reset(fast)
            steps = 0
            while True:
                assert ol.dtype == np.float32 and np.array_equal(ol, with_leader_features(of.reshape(-1)))
                assert lead.observation_space.contains(ol)
                a = (expert(fast) if steps < 25 else rng.uniform(-1, 1, 2)).astype(np.float32)
                rf, rl = fast.step(a), lead.step(a)
                of, ol = rf[0], rl[0]
                assert rf[1:4] == rl[1:4]
                steps += 1
                if rf[2] or rf[3]:
                    break
            assert np.array_equal(ol, with_leader_features(of.reshape(-1)))
    finally:
        fast.close()
        lead.close()


def test_leader_features_is_a_highway_styles_option_only():
    from common.config import ConfigError, TrainConfig
    assert TrainConfig.from_mapping({"env": "highway-styles"}).leader_features           # its default
    stock = TrainConfig.from_mapping({"env": "highway-styles", "leader_features": False, "lane_features": False,
                                      "encoder_hide": "0,1,5,9,13,17"})
    assert not stock.leader_features and not stock.lane_features
    assert task.spec(leader_features=False).obs_dim == 20 and task.spec(leader_features=True).obs_dim == 23
    for env in ("circle", "gym:Pendulum-v1", "maze3"):
        with pytest.raises(ConfigError, match="leader_features=True is an option of the task 'highway-styles' only"):
            TrainConfig.from_mapping({"env": env, "leader_features": True})
    assert not TrainConfig.from_mapping({"env": "circle", "leader_features": False}).leader_features


# ---------------------------------------------------------------------------------------------
# lane_features: the lanes beside the ego's, appended after the leader features
# ---------------------------------------------------------------------------------------------


def _lanes_by_hand(flat):
    """The six lane features of one flat observation (20,), by a plain loop over the four rows."""
    ego_y, ego_vx = flat[1] * highway.Y_RANGE, flat[2] * highway.V_RANGE
    lane = min(max(int(round(ego_y / 4.0)), 0), 2)
    out = []
    for side in (-1, 1):
        if not 0 <= lane + side <= 2:
            out += [0.0, 0.0, 0.0]
            continue
        best = None
        for car in range(1, highway.OBSERVED):
            row = flat[4 * car: 4 * car + 4]
            dx, dy, dvx = row[0] * highway.X_RANGE, row[1] * highway.Y_RANGE, row[2] * highway.V_RANGE
            if any(v != 0 for v in row) and abs(dy - 4.0 * side) < 2.0 and (best is None or dx < best[0]):
                best = (dx, dvx)
        out += [1.0, 1.0, 0.0] if best is None else [1.0, best[0] / 200.0, -best[1] / 10.0]
    del ego_vx
    return out


def test_lane_features_against_hand_values():
    from common.highway_obs import lane_features
    o = _obs([(0, 4, 20, 0), (0, 0.3, 25, 0), (0, 7.6, 20, 0), (0, 4, 20, 0)],
             [[(40, -4.5, -5, 0), (-6, 3.0, 2, 0), (20, 4.2, 0, 0), (80, -3.8, 0, 0)],   # middle lane
              [(30, 4.0, 5, 0)],                  # the left edge: no left lane; right 30 m ahead, opening 5 m/s
              [(50, -4.1, 0, 0)],                 # the right edge; left 50 m ahead, same speed
              [(10, 0.0, 0, 0)]])                 # only a car ahead in its own lane
    f = lane_features(o)
    assert f.dtype == np.float32 and f.shape == (4, 6)
    np.testing.assert_allclose(f, [[1, 0.2, 0.5, 1, -0.03, -0.2],
                                   [0, 0, 0, 1, 0.15, -0.5],
                                   [1, 0.25, 0, 0, 0, 0],
                                   [1, 1, 0, 1, 1, 0]], atol=1e-6)


def test_lane_features_equal_a_plain_loop_on_random_traffic():
    from common.highway_obs import with_lane_features, with_leader_features
    rng = np.random.default_rng(5)
    o = rng.uniform(-0.6, 0.6, (400, 20))
    o[:, 1] = rng.uniform(-0.05, 0.72, 400)                       # the ego's y: every lane, and between
    o[:, 4::4] = rng.uniform(-0.05, 0.6, (400, 4))
    o[:, 5::4] = rng.uniform(-0.75, 0.75, (400, 4))               # relative y within two lanes either side
    gone = rng.random((400, 4)) < 0.2
    for car in range(4):
        o[gone[:, car], 4 * (car + 1): 4 * (car + 2)] = 0.0
    o = o.astype(np.float32)
    out = with_lane_features(o)
    assert out.shape == (400, 29) and np.array_equal(out[:, :23], with_leader_features(o))
    want = np.array([_lanes_by_hand(r.astype(np.float64)) for r in o])
    np.testing.assert_allclose(out[:, 23:], want, atol=1e-6)
    for j in (0, 3):                                              # edges, free lanes and cars beside all occur
        assert 0.1 < np.mean(want[:, j] == 0) < 0.6
        assert 0.05 < np.mean(want[:, j + 1] == 1.0) < 0.9 and np.any((want[:, j + 1] > 0) & (want[:, j + 1] < 1))
    with pytest.raises(ValueError, match="20 columns"):
        with_lane_features(o[:, :16])


def test_the_lanes_environment_is_the_fast_one_with_both_feature_sets_appended():
    from common.highway_obs import LANE_NAMES, LEADER_NAMES, with_lane_features
    fast = highway.make_env()
    lanes = gymnasium.make(highway.LANES_ENV_ID, max_episode_steps=highway.MAX_STEPS, **highway.env_kwargs())
    assert lanes.observation_space.shape == (29,)
    assert lanes.get_wrapper_attr("feature_names") == LEADER_NAMES + LANE_NAMES
    rng = np.random.default_rng(2)
    seen = np.zeros(6)
    try:
        for ep in range(2):
            expert = highway.StyleExpert(highway.STYLES[ep])
            of, _ = fast.reset(seed=50 + ep)
            ol, _ = lanes.reset(seed=50 + ep)
            expert.reset(fast)
            steps = 0
            while True:
                assert ol.dtype == np.float32 and np.array_equal(ol, with_lane_features(of.reshape(-1)))
                assert lanes.observation_space.contains(ol)
                seen += ol[23:] != 0
                a = (expert(fast) if steps < 25 else rng.uniform(-1, 1, 2)).astype(np.float32)
                rf, rl = fast.step(a), lanes.step(a)
                of, ol = rf[0], rl[0]
                assert rf[1:4] == rl[1:4]
                steps += 1
                if rf[2] or rf[3]:
                    break
    finally:
        fast.close()
        lanes.close()
    assert seen[[0, 1, 3, 4]].min() > 0                          # real traffic fills the lane columns


def test_lane_features_is_a_highway_styles_option_that_needs_the_leader_features():
    from common.config import ConfigError, TrainConfig
    assert TrainConfig.from_mapping({"env": "highway-styles"}).lane_features              # on by default
    assert task.spec(leader_features=True, lane_features=True).obs_dim == 29
    with pytest.raises(ConfigError, match="lane_features=True needs leader_features=True.*encoder_hide=0,1,5,9,13,17"):
        TrainConfig.from_mapping({"env": "highway-styles", "leader_features": False})
    with pytest.raises(ConfigError, match="lane_features=True needs leader_features=True"):
        task.spec(leader_features=False, lane_features=True)
    with pytest.raises(ConfigError, match="lane_features=True is an option of the task 'highway-styles' only"):
        TrainConfig.from_mapping({"env": "circle", "lane_features": True})


def test_a_default_run_has_the_lane_features_and_is_judged_on_its_first_20_columns(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--env", "highway-styles", "--iterations", "1", "--out", str(run), *TINY]) == 0   # default
    capsys.readouterr()
    assert main(["eval", str(run), "--samples", "3", "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["environment"] == highway.LANES_ENV_ID and len(res["sample_statistics"]) == 3
    assert main(["generate", str(run), "--samples", "2"]) == 0
    g = np.load(json.loads(capsys.readouterr().out)["npz"])
    n = int(g["lengths"][0])
    o = g["observations"][0, : n + 1]
    from common.highway_obs import with_lane_features
    assert o.shape[1] == 29 and np.array_equal(o, with_lane_features(o[:, :20]))


def test_a_dataset_trains_with_the_leader_features_and_is_judged_on_its_first_20_columns(tmp_path, capsys):
    assert main(["demos", "--env", "highway-styles", "--per-mode", "3", "--out", "mmgail/hw-lead-v0"]) == 0
    capsys.readouterr()
    run = tmp_path / "run"
    assert main(["train", "--env", "highway-styles", "--demos", "mmgail/hw-lead-v0", "--iterations", "1",
                 "--out", str(run), "--set", "heldout_fraction=0.34", "--set", "lane_features=false",
                 "--set", "encoder_hide=0,1,5,9,13,17", *TINY]) == 0                   # the car ahead alone
    capsys.readouterr()
    assert main(["eval", str(run), "--samples", "3", "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["environment"] == highway.LEADER_ENV_ID and len(res["sample_statistics"]) == 3
    assert main(["generate", str(run), "--samples", "2"]) == 0
    g = np.load(json.loads(capsys.readouterr().out)["npz"])
    n = int(g["lengths"][0])
    o = g["observations"][0, : n + 1]
    from common.highway_obs import with_leader_features
    assert o.shape[1] == 23 and np.array_equal(o, with_leader_features(o[:, :20]))
    np.testing.assert_array_equal(highway.episode_stats(o), highway.episode_stats(o[:, :20]))
    from common.demos import DemoFileError
    from learner.data.tasks.gym import read_demos
    rec = read_demos("mmgail/hw-lead-v0", min_length=1)
    assert task.observed(rec, False) is rec
    with pytest.raises(DemoFileError, match=r"have 20 observation values a step .* got \[23\]"):
        task.observed(task.observed(rec, True), True)
