"""Motion synthesis: poses, rotations, FK, the gait generator, AMASS/BVH loaders and writer, the
pose manifold, the motion task, decoded output."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common import pose as P
from common.config import TrainConfig
from common.motion_data import (MotionDataError, generate_gaits, load_amass_file, load_bvh_file,
                                load_motion_source, write_bvh)


def _random_aa(n, rng, max_angle=3.0):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0.0, max_angle, size=(n, 1))


# ---------------------------------------------------------------------------------------------
# rotations and FK
# ---------------------------------------------------------------------------------------------

def test_axis_angle_matrix_hand_values_and_round_trip():
    R = P.axis_angle_to_matrix(np.array([0.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(R @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(P.axis_angle_to_matrix(np.zeros(3)), np.eye(3))
    rng = np.random.default_rng(0)
    aa = _random_aa(500, rng)
    Rs = P.axis_angle_to_matrix(aa)
    np.testing.assert_allclose(Rs @ np.swapaxes(Rs, -1, -2), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-12)
    np.testing.assert_allclose(P.matrix_to_axis_angle(Rs), aa, atol=1e-9)
    # near pi the quaternion path must still give the same rotation
    near = np.array([[0.0, math.pi - 1e-7, 0.0], [math.pi, 0.0, 0.0]])
    np.testing.assert_allclose(P.axis_angle_to_matrix(P.matrix_to_axis_angle(P.axis_angle_to_matrix(near))),
                               P.axis_angle_to_matrix(near), atol=1e-6)


def test_euler_zxy_round_trip_and_order():
    rng = np.random.default_rng(1)
    Rs = P.axis_angle_to_matrix(_random_aa(300, rng, 2.5))
    e = P.matrix_to_euler_zxy(Rs)
    np.testing.assert_allclose(P.euler_to_matrix(e, "ZXY"), Rs, atol=1e-10)
    a = np.array([0.3, -0.2, 0.5])
    naive = P._axis_rot("Z", a[0]) @ P._axis_rot("X", a[1]) @ P._axis_rot("Y", a[2])
    np.testing.assert_allclose(P.euler_to_matrix(a, "ZXY"), naive)


def test_fk_rest_pose_is_sum_of_offsets_and_bones_keep_length():
    fk = P.forward_kinematics(np.zeros((1, P.POSE_DIM)))[0]
    pelvis = np.array([0.0, P.PELVIS_HEIGHT, 0.0])
    i = P.JOINT_NAMES.index
    expect_knee = pelvis + P.OFFSETS[i("L_Hip")] + P.OFFSETS[i("L_Knee")]
    np.testing.assert_allclose(fk[i("L_Knee") + 1], expect_knee)
    expect_wrist = pelvis + sum(P.OFFSETS[i(n)] for n in ("Spine1", "Spine2", "Spine3", "L_Collar", "L_Shoulder",
                                                              "L_Elbow", "L_Wrist"))
    np.testing.assert_allclose(fk[i("L_Wrist") + 1], expect_wrist)
    rng = np.random.default_rng(2)
    poses = _random_aa(4 * P.NUM_JOINTS, rng, 1.5).reshape(4, P.POSE_DIM)
    fk = P.forward_kinematics(poses)
    for a, b in P.BONES:
        np.testing.assert_allclose(np.linalg.norm(fk[:, b] - fk[:, a], axis=-1),
                                   np.linalg.norm(P.OFFSETS[b - 1]), atol=1e-12)


def test_hip_flexion_sign_moves_knee_forward():
    p = np.zeros((1, P.POSE_DIM))
    p[0, 0] = -0.5            # left hip, about x, negative = flexion (leg forward, +z)
    knee = P.forward_kinematics(p)[0, P.JOINT_NAMES.index("L_Knee") + 1]
    assert knee[2] > 0.15
    np.testing.assert_allclose(P.hip_flexion(p), [-0.5], atol=1e-12)


def test_dominant_frequency_of_a_sine():
    fps = 30.0
    t = np.arange(128) / fps
    for f in (0.9, 1.3, 1.55):
        x = np.sin(2 * np.pi * f * t + 0.4) + 0.05 * np.sin(2 * np.pi * 3 * f * t)
        assert abs(P.dominant_frequency(x, fps) - f) < 0.02


def test_resample_halves_frames_and_interpolates_rotations():
    T = 61
    rate = np.linspace(0.0, 1.2, T)                  # rotation about x growing linearly
    poses = np.zeros((T, P.POSE_DIM))
    poses[:, 0] = rate
    out = P.resample_poses(poses, 60.0, 30.0)
    assert out.shape == (31, P.POSE_DIM)
    np.testing.assert_allclose(out[:, 0], rate[::2], atol=1e-9)
    up = P.resample_poses(poses[:3], 60.0, 120.0)
    np.testing.assert_allclose(up[1, 0], 0.5 * (rate[0] + rate[1]), atol=1e-9)


# ---------------------------------------------------------------------------------------------
# generator
# ---------------------------------------------------------------------------------------------

def test_generator_deterministic_within_limits_and_gaits_differ():
    a = generate_gaits(12, frames=96, fps=30.0, seed=3)
    b = generate_gaits(12, frames=96, fps=30.0, seed=3)
    c = generate_gaits(12, frames=96, fps=30.0, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a.clips, b.clips))
    assert not np.array_equal(a.clips[0], c.clips[0])
    assert len(a.clips) == 24 and list(a.mode_names) == ["walk", "run"]
    assert P.within_limits(a.all_frames()).all()
    cad = np.array([P.dominant_frequency(P.hip_flexion(x), 30.0) for x in a.clips])
    walk, run = cad[a.modes == 0], cad[a.modes == 1]
    assert 0.7 < walk.min() and walk.max() < 1.15
    assert 1.2 < run.min() and run.max() < 1.7
    knee = P.JOINT_NAMES.index("L_Knee") * 3
    peak = [x[:, knee].max() for x in a.clips]
    assert np.mean(peak[12:]) > np.mean(peak[:12]) + 0.4     # running bends the knee more


def test_clip_to_limits_and_within_limits():
    p = np.zeros((2, P.POSE_DIM))
    p[1, P.JOINT_NAMES.index("L_Knee") * 3] = 3.5
    assert P.within_limits(p).tolist() == [True, False]
    assert P.within_limits(P.clip_to_limits(p)).all()


# ---------------------------------------------------------------------------------------------
# AMASS loader
# ---------------------------------------------------------------------------------------------

def test_amass_file_loads_body_poses_resampled(tmp_path):
    rng = np.random.default_rng(5)
    T = 40
    body = np.cumsum(rng.normal(0, 0.01, size=(T, 63)), axis=0)
    poses = np.concatenate([rng.normal(size=(T, 3)), body, rng.normal(size=(T, 90))], axis=1)
    f = tmp_path / "clip.npz"
    np.savez(f, poses=poses, mocap_framerate=np.array(60.0), trans=np.zeros((T, 3)))
    out = load_amass_file(f, fps=30.0)
    assert out.shape == (20, 63)
    np.testing.assert_allclose(out, body[::2], atol=1e-9)
    f2 = tmp_path / "newer.npz"
    np.savez(f2, poses=poses, mocap_frame_rate=np.array(30.0))
    np.testing.assert_allclose(load_amass_file(f2, fps=30.0), body, atol=1e-9)
    clips = load_motion_source(str(tmp_path), fps=30.0, per_mode=1, frames=8, seed=0)
    assert len(clips.clips) == 2 and clips.modes is None


@pytest.mark.parametrize("content, message", [
    (dict(mocap_framerate=np.array(60.0)), "no 'poses'"),
    (dict(poses=np.zeros((10, 156))), "mocap_framerate"),
    (dict(poses=np.zeros((10, 50)), mocap_framerate=np.array(60.0)), "(T, >= 66)"),
    (dict(poses=np.full((10, 156), np.nan), mocap_framerate=np.array(60.0)), "non-finite"),
    (dict(poses=np.zeros((10, 156)), mocap_framerate=np.array(-1.0)), "must be > 0"),
])
def test_amass_errors_name_the_file(tmp_path, content, message):
    f = tmp_path / "bad_clip.npz"
    np.savez(f, **content)
    with pytest.raises(MotionDataError) as e:
        load_amass_file(f, fps=30.0)
    assert "bad_clip.npz" in str(e.value) and message in str(e.value)


def test_amass_garbage_file_and_empty_dir(tmp_path):
    f = tmp_path / "garbage.npz"
    f.write_bytes(b"not a zip file at all")
    with pytest.raises(MotionDataError, match="garbage.npz"):
        load_amass_file(f, fps=30.0)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MotionDataError, match="no .npz or .bvh"):
        load_motion_source(str(empty), fps=30.0, per_mode=1, frames=8, seed=0)
    with pytest.raises(MotionDataError, match="not 'procedural'"):
        load_motion_source(str(tmp_path / "missing"), fps=30.0, per_mode=1, frames=8, seed=0)


# ---------------------------------------------------------------------------------------------
# BVH writer and loader
# ---------------------------------------------------------------------------------------------

def test_bvh_export_reads_back_with_bvhio(tmp_path):
    bvhio = pytest.importorskip("bvhio")
    clip = generate_gaits(1, frames=45, fps=30.0, seed=0).clips[1]
    path = write_bvh(tmp_path / "run.bvh", clip, fps=30.0)
    bvh = bvhio.readAsBvh(str(path))
    assert bvh.FrameCount == 45
    assert abs(bvh.FrameTime - 1 / 30) < 1e-6
    names = [row[0].Name for row in bvh.Root.layout()]
    assert all(len(row[0].Keyframes) == 45 for row in bvh.Root.layout())
    assert len(names) == 1 + P.NUM_JOINTS
    assert names[0] == P.ROOT_NAME and set(names[1:]) == set(P.JOINT_NAMES)
    # bvhio's own forward kinematics of the file agrees with ours (offsets in cm)
    hier = bvhio.readAsHierarchy(str(path))
    for frame in (0, 17, 44):
        hier.loadPose(frame)
        fk = P.forward_kinematics(clip[frame:frame + 1])[0] * 100.0
        for joint, _, _ in hier.layout():
            k = 0 if joint.Name == P.ROOT_NAME else P.JOINT_NAMES.index(joint.Name) + 1
            np.testing.assert_allclose(np.array(joint.PositionWorld), fk[k], atol=1e-3)


def test_bvh_round_trip_through_fk(tmp_path):
    clip = generate_gaits(1, frames=30, fps=30.0, seed=1).clips[0]
    path = write_bvh(tmp_path / "walk.bvh", clip, fps=30.0)
    back = load_bvh_file(path, fps=30.0)
    assert back.shape == clip.shape
    np.testing.assert_allclose(P.forward_kinematics(back), P.forward_kinematics(clip), atol=1e-5)


def test_bvh_with_mocap_joint_names_maps(tmp_path):
    clip = generate_gaits(1, frames=10, fps=30.0, seed=2).clips[0]
    text = write_bvh(tmp_path / "a.bvh", clip, fps=30.0).read_text()
    rename = {"Pelvis": "Hips", "L_Hip": "LeftUpLeg", "L_Knee": "LeftLeg", "L_Ankle": "LeftFoot",
              "L_Foot": "LeftToeBase", "L_Shoulder": "LeftArm", "L_Elbow": "LeftForeArm", "L_Wrist": "LeftHand",
              "L_Collar": "LeftShoulder"}
    for ours, theirs in rename.items():
        text = text.replace(f" {ours}\n", f" mixamorig:{theirs}\n")
    f = tmp_path / "mixamo.bvh"
    f.write_text(text)
    back = load_bvh_file(f, fps=30.0)
    np.testing.assert_allclose(P.forward_kinematics(back), P.forward_kinematics(clip), atol=1e-5)


def test_bvh_errors(tmp_path):
    clip = generate_gaits(1, frames=10, fps=30.0, seed=2).clips[0]
    text = write_bvh(tmp_path / "a.bvh", clip, fps=30.0).read_text()
    f = tmp_path / "noknee.bvh"
    f.write_text(text.replace(" L_Knee\n", " Thing\n"))
    with pytest.raises(MotionDataError) as e:
        load_bvh_file(f, fps=30.0)
    assert "noknee.bvh" in str(e.value) and "L_Knee" in str(e.value) and "cannot map" in str(e.value)
    f = tmp_path / "short.bvh"
    f.write_text(text[: len(text) - 200])
    with pytest.raises(MotionDataError, match="short.bvh.*MOTION has"):
        load_bvh_file(f, fps=30.0)
    f = tmp_path / "nothing.bvh"
    f.write_text("hello world")
    with pytest.raises(MotionDataError, match="not a BVH"):
        load_bvh_file(f, fps=30.0)


# ---------------------------------------------------------------------------------------------
# manifold
# ---------------------------------------------------------------------------------------------

def test_vae_loss_matches_naive_computation():
    from learner.data.manifold import MotionVAE, vae_loss
    torch.manual_seed(0)
    x = np.random.default_rng(0).normal(size=(6, 63))
    m = MotionVAE(latent=3, hidden=16, mean=x.mean(0), std=x.std(0) + 0.1)
    X = torch.as_tensor(x, dtype=torch.float32)
    loss, st = vae_loss(m, X, 0.3, torch.Generator().manual_seed(7))
    eps = torch.randn((6, 3), generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        h = m.enc((X - m.mean) / m.std)
        mu, lv = h[:, :3], h[:, 3:].clamp(-20, 5)
        rec = m.dec(mu + torch.exp(0.5 * lv) * eps)
        tgt = (X - m.mean) / m.std
        mse = sum(float(((rec[i] - tgt[i]) ** 2).sum()) for i in range(6)) / 6
        kl = sum(float(0.5 * (mu[i] ** 2 + lv[i].exp() - 1 - lv[i]).sum()) for i in range(6)) / 6
    assert abs(st["mse"] - mse) < 1e-4 and abs(st["kl"] - kl) < 1e-5
    assert abs(float(loss.detach()) - (mse + 0.3 * kl)) < 1e-4


def test_manifold_reconstructs_heldout_frames_and_saves(tmp_path):
    from learner.data import manifold as mf
    torch.set_num_threads(1)
    train = generate_gaits(16, frames=64, fps=30.0, seed=0).all_frames()
    held = generate_gaits(4, frames=64, fps=30.0, seed=9).all_frames()
    s = mf.ManifoldSettings(latent=8, hidden=128, epochs=12, batch=256, lr=1e-3, kl_weight=0.01, seed=0)
    model, info = mf.train_manifold(train, s, log=lambda m: None)
    err = mf.reconstruction_error(model, held)
    baseline = float(np.sqrt(np.mean((held - train.mean(0)) ** 2)))   # always predict the mean pose
    assert err["rms_rad"] < 0.06 and err["rms_rad"] < 0.25 * baseline, (err, baseline)
    key = s.key(mf.frames_digest(train))
    path = tmp_path / "manifold.pt"
    mf.save_manifold(path, model, key, info)
    again = mf.load_manifold(path, key)
    np.testing.assert_allclose(mf.encode_means(again, held[:5]), mf.encode_means(model, held[:5]))
    with pytest.raises(mf.ManifoldError, match="other motion data"):
        mf.load_manifold(path, "0" * 16)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(mf.ManifoldError, match="not a readable manifold"):
        mf.load_manifold(path, key)


def test_segments():
    from learner.data.manifold import segments
    x = np.arange(11)[:, None].astype(float)
    parts = segments(x, 4)
    assert [len(p) for p in parts] == [4, 4, 3]
    assert [len(p) for p in segments(np.arange(9)[:, None], 4)] == [4, 4]   # 1-frame tail dropped


# ---------------------------------------------------------------------------------------------
# the motion task end to end (tiny)
# ---------------------------------------------------------------------------------------------

SMALL = dict(env="motion", motion_clips_per_mode=6, motion_clip_frames=48, manifold_epochs=2,
             manifold_hidden=64, eval_trajectories=4, eval_samples=4, iterations=2, actors=2, horizon=32,
             minibatch=32, disc_minibatch=32, checkpoint_every=1)


def test_motion_task_on_manifold_and_without(tmp_path):
    from learner.data.task import load_task
    cfg = TrainConfig(**SMALL, motion_segment=20)
    task = load_task(cfg, tmp_path, log=lambda m: None)
    assert (tmp_path / "manifold.pt").is_file()
    assert task.spec.dim == 8 and task.spec.obs_dim == 40 and task.spec.act_dim == 8
    assert max(len(p) for p in task.train.positions) <= 20
    assert set(task.train.modes.tolist()) == {0, 1} and task.train.mode_names == ("walk", "run")
    pts = np.concatenate(task.train.positions)
    assert np.all(pts > np.array(task.spec.low)) and np.all(pts < np.array(task.spec.high))
    again = load_task(cfg, tmp_path, log=lambda m: None, must_have_manifold=True)   # loaded, same experts
    assert again.train.digest() == task.train.digest()
    raw = load_task(cfg.replace(motion_manifold=False), None, log=lambda m: None)
    assert raw.spec.dim == 63 and raw.motion.manifold is None
    np.testing.assert_allclose(raw.motion.to_poses(raw.train.positions[0]), raw.train.positions[0])
    with pytest.raises(Exception, match="no motion manifold"):
        load_task(cfg, tmp_path / "other", log=lambda m: None, must_have_manifold=True)


def _gait_clip(freq, hip_amp, knee, elbow, frames=120, fps=30.0):
    """A clip whose left hip swings as hip_amp * sin(2 pi freq t), knees held at ``knee`` and
    elbows at +-``elbow`` (the rest of the pose zero)."""
    t = np.arange(frames) / fps
    p = np.zeros((frames, P.POSE_DIM))
    j = P.JOINT_NAMES.index
    p[:, 3 * j("L_Hip")] = hip_amp * np.sin(2 * np.pi * freq * t)
    p[:, 3 * j("L_Knee")] = p[:, 3 * j("R_Knee")] = knee
    p[:, 3 * j("L_Elbow") + 1], p[:, 3 * j("R_Elbow") + 1] = -elbow, elbow
    return p


def test_gait_stats_and_stride_speed_by_hand():
    from learner.eval.motion_out import LEG_LENGTH, gait_stats, stride_speed
    s = gait_stats(_gait_clip(1.0, 0.4, 0.7, 0.3, frames=300), 30.0)
    assert s[0] == pytest.approx(1.0, abs=0.01)
    # 5th to 95th percentile of 0.4 sin over whole cycles: 2 * 0.4 * sin(0.45 pi)
    assert s[1] == pytest.approx(0.8 * math.sin(0.45 * math.pi), abs=0.01)
    assert s[2] == pytest.approx(0.7) and s[3] == pytest.approx(0.3)
    assert np.isnan(gait_stats(np.zeros((5, P.POSE_DIM)), 30.0)).all()
    j = P.JOINT_NAMES.index
    leg = np.linalg.norm(P.OFFSETS[j("L_Knee")]) + np.linalg.norm(P.OFFSETS[j("L_Ankle")])
    assert LEG_LENGTH == pytest.approx(leg)
    assert stride_speed(1.5, 1.0) == pytest.approx(4 * leg * math.sin(0.5) * 1.5)


def test_gait_judge_ranges_labels_and_rules():
    from learner.eval.motion_out import GAIT_WIDEN, gait_reference, gait_stats, judge_gaits
    rng = np.random.default_rng(0)
    walk = [_gait_clip(rng.uniform(0.8, 1.0), rng.uniform(0.35, 0.45), rng.uniform(0.9, 1.1), rng.uniform(0.25, 0.35))
            for _ in range(40)]
    run = [_gait_clip(rng.uniform(1.3, 1.6), rng.uniform(0.6, 0.7), rng.uniform(1.7, 1.9), rng.uniform(1.25, 1.35))
           for _ in range(40)]
    modes = np.array([0] * 40 + [1] * 40)
    ref = gait_reference(walk + run, modes, 30.0)
    stats = np.array([gait_stats(c, 30.0) for c in walk])
    lo, hi = np.percentile(stats, 1, axis=0), np.percentile(stats, 99, axis=0)
    np.testing.assert_allclose(ref[0]["low"], lo - GAIT_WIDEN * (hi - lo))
    np.testing.assert_allclose(ref[0]["high"], hi + GAIT_WIDEN * (hi - lo))
    probe = np.array([gait_stats(c, 30.0) for c in (
        _gait_clip(0.9, 0.4, 1.0, 0.3),       # a walk
        _gait_clip(1.45, 0.65, 1.8, 1.3),     # a run
        _gait_clip(1.45, 0.65, 1.8, 1.1),     # a run with its elbows too straight: nearest run, out of range
        _gait_clip(0.9, 0.4, 1.0, 0.3),       # a walk that ended early
        np.zeros((120, P.POSE_DIM)),          # frozen
    )])
    j = judge_gaits(probe, np.array([False, False, False, True, False]), ref)
    assert j["labels"][:4].tolist() == [0, 1, 1, 0]
    assert j["precise"].tolist() == [True, True, False, False, False]
    assert j["distance"][0] < j["distance"][2]


def test_motion_train_generate_interpolate_eval(tmp_path, capsys):
    from learner.tools.cli import main
    run = tmp_path / "run"
    sets = [f"--set={k}={v}" for k, v in SMALL.items() if k not in ("env", "iterations", "actors")]
    assert main(["train", "--runtime", "inline", "--env", "motion", "--out", str(run), "--iterations", "2",
                 "--actors", "2", *sets]) == 0
    assert (run / "manifold.pt").is_file()
    capsys.readouterr()
    assert main(["generate", str(run), "--interpolate", "-1,0", "1,0.5", "--steps", "3", "--length", "20"]) == 0
    import json
    info = json.loads(capsys.readouterr().out)
    assert len(info["z"]) == 3 and info["z"][0] == [-1.0, 0.0] and info["z"][2] == [1.0, 0.5]
    assert len(info["motion"]["bvh"]) == 3
    for f in info["motion"]["bvh"]:
        back = load_bvh_file(f, fps=30.0)
        assert 2 <= len(back) <= 21
    assert Path(info["motion"]["strip_png"]).stat().st_size > 1000
    assert Path(info["motion"]["manifold_png"]).stat().st_size > 1000
    assert main(["eval", str(run), "--trajectories", "4", "--samples", "4", "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["env"] == "motion" and res["r_mse"] >= 0 and set(res["mode_coverage"]) == {"walk", "run"}
    assert len(res["interpolation"]["cadence_hz"]) == 7 and isinstance(res["interpolation"]["monotonic"], bool)
    # precision by the gait judge; the pose-MSE numbers kept beside it
    assert "nearest gait" in res["precision_rule"] and set(res["gait_share"]) == {"walk", "run"}
    assert 0.0 <= res["precision"] <= 1.0 and 0.0 <= res["precision_pose_mse"] <= 1.0
    assert sum(res["gait_share"].values()) == pytest.approx(1.0)
    assert res["heldout_self_precision"] == 1.0 and 0.0 <= res["demonstration_precision"] <= 1.0
    pair = res["interpolation_pairs"][0]
    assert set(pair["features"]) == {"stride_speed", "cadence_hz", "hip_swing_rad"}
    assert res["interpolation_summary"]["measured_on"] in (["stride_speed"], ["progress"])


def test_no_manifold_flag_needs_motion(capsys):
    from learner.tools.cli import main
    assert main(["train", "--env", "circle", "--no-manifold", "--iterations", "1"]) == 2
    assert "--no-manifold applies to a task with a pose manifold (motion), not 'circle'" in capsys.readouterr().err
