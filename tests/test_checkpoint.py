"""learner/data/checkpoint.py: atomic keep-last-N checkpoints, fallback past broken files."""

import json
import os

import numpy as np
import pytest
import torch

from learner.data.checkpoint import (
    FORMAT,
    CheckpointError,
    checkpoint_dir,
    list_checkpoints,
    load_latest,
    read_checkpoint,
    save_checkpoint,
)

torch.set_num_threads(1)


def names(paths):
    return [p.name for p in paths]


class Collect:
    def __init__(self):
        self.msgs = []

    def __call__(self, msg):
        self.msgs.append(msg)


class NotAllowed:
    """A plain Python object: ``weights_only`` loading must refuse to build it."""

    def __init__(self, x):
        self.x = x


# ---------------------------------------------------------------------------- save / list


def test_save_writes_named_file_with_format_and_iteration(tmp_path):
    p = save_checkpoint(tmp_path, 7, {"a": 1}, keep=3)
    assert p == checkpoint_dir(tmp_path) / "ckpt_00000007.pt"
    assert p.is_file()
    data = read_checkpoint(p)
    assert data == {"format": FORMAT, "iteration": 7, "a": 1}


def test_list_is_empty_without_directory(tmp_path):
    assert list_checkpoints(tmp_path) == []
    assert list_checkpoints(tmp_path / "does-not-exist") == []


def test_list_orders_by_iteration_not_by_write_order(tmp_path):
    for it in (100, 2, 10, 9):
        save_checkpoint(tmp_path, it, {"it": it}, keep=10)
    assert names(list_checkpoints(tmp_path)) == [
        "ckpt_00000002.pt", "ckpt_00000009.pt", "ckpt_00000010.pt", "ckpt_00000100.pt"]


def test_list_ignores_other_files(tmp_path):
    save_checkpoint(tmp_path, 3, {}, keep=3)
    d = checkpoint_dir(tmp_path)
    for junk in ("ckpt_3.pt", "ckpt_00000004.pt.bak", "notes.txt", ".tmp_ckpt_00000005.pt.123",
                 "ckpt_0000000x.pt"):
        (d / junk).write_bytes(b"x")
    assert names(list_checkpoints(tmp_path)) == ["ckpt_00000003.pt"]


def test_keep_last_n_prunes_oldest(tmp_path):
    for it in range(1, 6):
        save_checkpoint(tmp_path, it * 10, {"it": it}, keep=3)
        assert len(list_checkpoints(tmp_path)) == min(it, 3)
    assert names(list_checkpoints(tmp_path)) == ["ckpt_00000030.pt", "ckpt_00000040.pt", "ckpt_00000050.pt"]
    assert sorted(os.listdir(checkpoint_dir(tmp_path))) == [
        "ckpt_00000030.pt", "ckpt_00000040.pt", "ckpt_00000050.pt"]


def test_keep_one(tmp_path):
    save_checkpoint(tmp_path, 1, {}, keep=1)
    save_checkpoint(tmp_path, 2, {}, keep=1)
    assert names(list_checkpoints(tmp_path)) == ["ckpt_00000002.pt"]


def test_saving_same_iteration_replaces(tmp_path):
    save_checkpoint(tmp_path, 5, {"v": 1}, keep=3)
    save_checkpoint(tmp_path, 5, {"v": 2}, keep=3)
    assert names(list_checkpoints(tmp_path)) == ["ckpt_00000005.pt"]
    assert load_latest(tmp_path)[1]["v"] == 2


def test_no_temp_files_left_after_save(tmp_path):
    for it in range(3):
        save_checkpoint(tmp_path, it, {"w": torch.ones(4)}, keep=2)
    left = os.listdir(checkpoint_dir(tmp_path))
    assert sorted(left) == ["ckpt_00000001.pt", "ckpt_00000002.pt"]


def test_failed_save_leaves_no_temp_and_keeps_old(tmp_path):
    save_checkpoint(tmp_path, 1, {"v": 1}, keep=3)
    with pytest.raises(Exception):
        save_checkpoint(tmp_path, 2, {"bad": lambda: 0}, keep=3)  # lambdas do not pickle
    assert os.listdir(checkpoint_dir(tmp_path)) == ["ckpt_00000001.pt"]
    assert load_latest(tmp_path)[1]["v"] == 1


# ---------------------------------------------------------------------------- load_latest


def test_load_latest_returns_newest(tmp_path):
    for it in (1, 2, 3):
        save_checkpoint(tmp_path, it, {"v": it * 11}, keep=5)
    warn = Collect()
    path, data = load_latest(tmp_path, warn=warn)
    assert path.name == "ckpt_00000003.pt"
    assert data["iteration"] == 3 and data["v"] == 33
    assert warn.msgs == []


def test_truncated_newest_falls_back_and_warns(tmp_path):
    save_checkpoint(tmp_path, 1, {"w": torch.arange(64.0)}, keep=5)
    good = save_checkpoint(tmp_path, 2, {"w": torch.arange(64.0) * 2}, keep=5)
    newest = save_checkpoint(tmp_path, 3, {"w": torch.arange(64.0) * 3}, keep=5)
    size = newest.stat().st_size
    with open(newest, "r+b") as fh:
        fh.truncate(size // 2)
    warn = Collect()
    path, data = load_latest(tmp_path, warn=warn)
    assert path == good
    assert data["iteration"] == 2
    assert torch.equal(data["w"], torch.arange(64.0) * 2)
    assert len(warn.msgs) == 1
    assert newest.name in warn.msgs[0]


def test_default_warn_goes_to_stderr(tmp_path, capsys):
    save_checkpoint(tmp_path, 1, {}, keep=5)
    bad = save_checkpoint(tmp_path, 2, {}, keep=5)
    bad.write_bytes(b"")
    path, _ = load_latest(tmp_path)
    assert path.name == "ckpt_00000001.pt"
    err = capsys.readouterr().err
    assert bad.name in err


def test_two_broken_newest_warn_twice(tmp_path):
    save_checkpoint(tmp_path, 1, {"v": "ok"}, keep=5)
    for it in (2, 3):
        p = save_checkpoint(tmp_path, it, {}, keep=5)
        p.write_bytes(os.urandom(200))
    warn = Collect()
    path, data = load_latest(tmp_path, warn=warn)
    assert path.name == "ckpt_00000001.pt" and data["v"] == "ok"
    assert len(warn.msgs) == 2
    assert "ckpt_00000003.pt" in warn.msgs[0] and "ckpt_00000002.pt" in warn.msgs[1]


def test_all_broken_raises(tmp_path):
    for it in (1, 2):
        save_checkpoint(tmp_path, it, {}, keep=5).write_bytes(b"garbage")
    warn = Collect()
    with pytest.raises(CheckpointError, match="no usable checkpoint") as e:
        load_latest(tmp_path, warn=warn)
    msg = str(e.value)
    assert "\n" not in msg and "ckpt_00000002.pt: not a checkpoint" in msg and "1 older one(s) refused" in msg
    assert warn.msgs == []          # said once, in the error, not also as warnings


def test_no_checkpoints_raises(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoints"):
        load_latest(tmp_path)
    checkpoint_dir(tmp_path).mkdir(parents=True)
    (checkpoint_dir(tmp_path) / "notes.txt").write_text("hi")
    with pytest.raises(CheckpointError, match="no checkpoints"):
        load_latest(tmp_path)


# ---------------------------------------------------------------------------- foreign files


def _place(tmp_path, it):
    d = checkpoint_dir(tmp_path)
    d.mkdir(parents=True, exist_ok=True)
    return d / f"ckpt_{it:08d}.pt"


def test_foreign_dict_without_format_refused(tmp_path):
    p = _place(tmp_path, 4)
    torch.save({"iteration": 4, "model": {"w": torch.zeros(2)}}, p)
    with pytest.raises(CheckpointError, match="not an mmgail checkpoint"):
        read_checkpoint(p)


def test_foreign_dict_with_other_format_refused(tmp_path):
    p = _place(tmp_path, 4)
    torch.save({"format": "something-else-v9", "iteration": 4}, p)
    with pytest.raises(CheckpointError, match="something-else-v9"):
        read_checkpoint(p)


def test_foreign_non_dict_refused(tmp_path):
    p = _place(tmp_path, 4)
    torch.save([FORMAT, 1, 2], p)
    with pytest.raises(CheckpointError, match="not an mmgail checkpoint"):
        read_checkpoint(p)


def test_random_bytes_refused(tmp_path):
    p = _place(tmp_path, 4)
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        read_checkpoint(p)


def test_truncated_and_empty_checkpoints_say_so_in_one_line(tmp_path):
    good = save_checkpoint(tmp_path, 1, {"w": torch.zeros(100)}, keep=5)
    data = good.read_bytes()
    for it, content, why in ((2, data[: len(data) // 2], "truncated"), (3, b"", "empty")):
        p = _place(tmp_path, it)
        p.write_bytes(content)
        with pytest.raises(CheckpointError) as e:
            read_checkpoint(p)
        assert str(e.value).startswith(f"{p}: ") and why in str(e.value) and "\n" not in str(e.value)


def test_missing_path_refused(tmp_path):
    with pytest.raises(CheckpointError):
        read_checkpoint(tmp_path / "ckpt_00000001.pt")


def test_load_latest_skips_foreign_newest(tmp_path):
    save_checkpoint(tmp_path, 1, {"v": 1}, keep=5)
    torch.save({"iteration": 2}, _place(tmp_path, 2))
    warn = Collect()
    path, data = load_latest(tmp_path, warn=warn)
    assert path.name == "ckpt_00000001.pt" and data["v"] == 1
    assert len(warn.msgs) == 1 and "ckpt_00000002.pt" in warn.msgs[0]


def test_arbitrary_objects_refused_by_weights_only(tmp_path):
    # a file with the right format key but a pickled Python object: weights_only must refuse
    p = _place(tmp_path, 6)
    torch.save({"format": FORMAT, "iteration": 6, "obj": NotAllowed(3)}, p)
    with pytest.raises(CheckpointError, match="not a plain weights file") as e:
        read_checkpoint(p)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(p))


# ---------------------------------------------------------------------------- payload round trip


def test_payload_with_rng_string_and_tensors_reads_back_equal(tmp_path):
    rng = np.random.default_rng(12345)
    rng.random(17)  # advance off the seed state
    rng_str = json.dumps(rng.bit_generator.state)
    gen = torch.Generator().manual_seed(99)
    model = {"layer.weight": torch.randn(3, 4, generator=gen), "layer.bias": torch.zeros(3),
             "steps": torch.tensor(5, dtype=torch.int64), "mask": torch.tensor([True, False])}
    payload = {
        "learner": {"nets": model, "numpy_rng": rng_str, "torch_gen": gen.get_state(),
                    "beta": 0.125, "version": 42,
                    "opt": {"state": {0: {"exp_avg": torch.ones(2, dtype=torch.float64)}},
                            "param_groups": [{"lr": 1e-4, "params": [0]}]}},
        "config": {"lr": 1e-4, "env": "circle", "normalize_advantages": True},
        "env_steps": 123456, "expert_digest": "abc123", "spec_name": "circle",
        "none": None, "tuple": (1, 2.5, "x"),
    }
    save_checkpoint(tmp_path, 50, payload, keep=3)
    path, data = load_latest(tmp_path, warn=Collect())
    assert data["format"] == FORMAT and data["iteration"] == 50
    got = data["learner"]
    assert set(got["nets"]) == set(model)
    for k, v in model.items():
        assert got["nets"][k].dtype == v.dtype
        assert torch.equal(got["nets"][k], v)
    assert got["numpy_rng"] == rng_str
    assert torch.equal(got["torch_gen"], gen.get_state())
    assert got["beta"] == 0.125 and got["version"] == 42
    assert torch.equal(got["opt"]["state"][0]["exp_avg"], torch.ones(2, dtype=torch.float64))
    assert got["opt"]["param_groups"] == [{"lr": 1e-4, "params": [0]}]
    for k in ("config", "env_steps", "expert_digest", "spec_name", "none", "tuple"):
        assert data[k] == payload[k]
    # the numpy generator state restores the same stream
    fresh = np.random.default_rng(0)
    fresh.bit_generator.state = json.loads(got["numpy_rng"])
    assert np.array_equal(fresh.random(5), rng.random(5))
    # tensors are on the CPU
    assert all(t.device.type == "cpu" for t in got["nets"].values())


def test_large_iteration_numbers_stay_visible_and_payload_cannot_override(tmp_path):
    save_checkpoint(tmp_path, 5, {"iteration": 99, "format": "x"}, keep=3)
    save_checkpoint(tmp_path, 123456789, {}, keep=3)
    paths = list_checkpoints(tmp_path)
    assert [p.name for p in paths] == ["ckpt_00000005.pt", "ckpt_123456789.pt"]
    data = read_checkpoint(paths[0])
    assert data["iteration"] == 5
    with pytest.raises(ValueError):
        save_checkpoint(tmp_path, 6, {}, keep=0)


def test_pruning_counts_readable_checkpoints_only(tmp_path):
    """An unreadable file under a checkpoint name is neither counted nor deleted: with keep=1 the
    newest good checkpoint survives beside it (it used to delete every good one)."""
    from learner.data.checkpoint import list_checkpoints, save_checkpoint
    save_checkpoint(tmp_path, 1, {"v": 1}, keep=1)
    broken = tmp_path / "checkpoints" / "ckpt_00000005.pt"
    broken.write_bytes(b"not a checkpoint")
    newest = save_checkpoint(tmp_path, 3, {"v": 3}, keep=1)    # older than the broken name
    assert list_checkpoints(tmp_path) == [newest, broken]
    save_checkpoint(tmp_path, 9, {"v": 9}, keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["ckpt_00000003.pt", "ckpt_00000005.pt",
                                                            "ckpt_00000009.pt"]
    save_checkpoint(tmp_path, 10, {"v": 10}, keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["ckpt_00000005.pt", "ckpt_00000009.pt",
                                                            "ckpt_00000010.pt"]


def test_stray_temp_files_are_removed(tmp_path):
    from learner.data.checkpoint import list_checkpoints, remove_stray_temp_files, save_checkpoint
    keep = save_checkpoint(tmp_path, 2, {}, keep=3)
    stray = tmp_path / "checkpoints" / ".tmp_ckpt_00000004.pt.999"
    stray.write_bytes(b"x")
    assert remove_stray_temp_files(tmp_path) == [stray]
    assert not stray.exists() and list_checkpoints(tmp_path) == [keep]
    assert remove_stray_temp_files(tmp_path / "nowhere") == []
