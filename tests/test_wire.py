"""Tests for the msgpack trajectory wire format (common/wire.py)."""

import ast
import inspect
import pickle
import threading

import msgpack
import numpy as np
import pytest

import common.wire as wire
from common.trajectory import Rollout
from common.wire import (REJECT_REASONS, SCHEMA_VERSION, RejectCounter, WireError, WireSpec,
                         decode_rollout, encode_rollout)

T, B, OD, AD, LD = 5, 3, 10, 2, 2
NUM_ACTORS, NUM_WINDOWS, CURRENT = 4, 50, 7
SPEC = WireSpec(obs_dim=OD, act_dim=AD, latent_dim=LD, num_actors=NUM_ACTORS, num_windows=NUM_WINDOWS,
                obs_abs_max=50.0, action_abs_max=50.0, logp_min=-1e3, logp_max=20.0, eps_abs_max=20.0)


def make_rollout(seed: int = 0, actor: int = 2, version: int = 6) -> Rollout:
    rng = np.random.default_rng(seed)
    dones = np.zeros((T, B), bool)
    dones[1, 0] = dones[4, 2] = dones[3, 1] = True
    truncated = np.zeros((T, B), bool)
    truncated[4, 2] = truncated[3, 1] = True     # two of the three ends by a time limit
    return Rollout(
        actor=actor, version=version,
        obs=rng.standard_normal((T, B, OD)).astype(np.float32),
        actions=rng.standard_normal((T, B, AD)).astype(np.float32),
        logp=rng.standard_normal((T, B)).astype(np.float32),
        dones=dones,
        window_idx=rng.integers(0, NUM_WINDOWS, (T, B)).astype(np.int64),
        eps=rng.standard_normal((T, B, LD)).astype(np.float32),
        last_obs=rng.standard_normal((B, OD)).astype(np.float32),
        episode_lengths=np.array([2, 17, 5], dtype=np.int64),
        truncated=truncated, final_obs=rng.standard_normal((2, OD)).astype(np.float32),
    )


def as_dict(r: Rollout | None = None) -> dict:
    """A valid message as a plain dict, to be damaged by a test and repacked."""
    return msgpack.unpackb(encode_rollout(r or make_rollout()), raw=False)


def pack(msg) -> bytes:
    return msgpack.packb(msg, use_bin_type=True)


def reason_of(buf: bytes, spec: WireSpec = SPEC, current_version: int = CURRENT) -> str:
    with pytest.raises(WireError) as ei:
        decode_rollout(buf, spec, current_version=current_version)
    assert ei.value.reason in REJECT_REASONS
    assert str(ei.value).startswith(ei.value.reason + ": ")
    return ei.value.reason


def set_array(msg: dict, name: str, arr: np.ndarray, dtype_str: str | None = None) -> dict:
    msg["arrays"][name] = {"dtype": dtype_str or arr.dtype.str, "shape": list(arr.shape),
                           "data": arr.tobytes()}
    return msg


# ---------------------------------------------------------------------------- round trip

def test_round_trip_exact():
    r = make_rollout(seed=3)
    buf = encode_rollout(r)
    assert isinstance(buf, bytes)
    d = decode_rollout(buf, SPEC, current_version=CURRENT)
    assert (d.actor, d.version) == (r.actor, r.version)
    assert type(d.actor) is int and type(d.version) is int
    for name in wire.ARRAY_DTYPES:
        a, b = getattr(r, name), getattr(d, name)
        assert b.dtype == a.dtype, name
        assert b.shape == a.shape, name
        np.testing.assert_array_equal(b, a, err_msg=name)
        assert b.flags.writeable and b.flags.c_contiguous and b.flags.owndata, name
    # the decoded arrays are copies: changing one does not touch the message
    d.obs[0, 0, 0] += 1.0
    again = decode_rollout(buf, SPEC, current_version=CURRENT)
    np.testing.assert_array_equal(again.obs, r.obs)


def test_layout_is_the_documented_contract():
    msg = as_dict()
    assert set(msg) == {"schema", "kind", "actor", "version", "arrays"}
    assert msg["schema"] == SCHEMA_VERSION == 2 and msg["kind"] == "rollout"
    expected = {"obs": ("<f4", [T, B, OD]), "actions": ("<f4", [T, B, AD]), "logp": ("<f4", [T, B]),
                "dones": ("|b1", [T, B]), "window_idx": ("<i8", [T, B]), "eps": ("<f4", [T, B, LD]),
                "last_obs": ("<f4", [B, OD]), "episode_lengths": ("<i8", [3]), "truncated": ("|b1", [T, B]),
                "final_obs": ("<f4", [2, OD])}
    assert set(msg["arrays"]) == set(expected)
    r = make_rollout()
    for name, (dt, shape) in expected.items():
        e = msg["arrays"][name]
        assert set(e) == {"dtype", "shape", "data"}
        assert e["dtype"] == dt and e["shape"] == shape
        assert e["data"] == np.ascontiguousarray(getattr(r, name), dtype=dt).tobytes()


def test_encode_casts_to_wire_dtypes_and_handles_views_and_no_episodes():
    r = make_rollout()
    base = np.asfortranarray(r.obs.astype(np.float64))   # float64, not C-contiguous
    dones = np.zeros((T, B), bool)
    r2 = Rollout(actor=np.int64(1), version=np.int32(0), obs=base, actions=r.actions, logp=r.logp,
                 dones=dones, window_idx=r.window_idx.astype(np.int32), eps=r.eps,
                 last_obs=r.last_obs[:, :], episode_lengths=np.zeros(0, np.int64))
    d = decode_rollout(encode_rollout(r2), SPEC, current_version=CURRENT)
    assert d.obs.dtype == np.float32 and d.window_idx.dtype == np.int64
    np.testing.assert_array_equal(d.obs, base.astype(np.float32))
    assert d.episode_lengths.shape == (0,) and (d.actor, d.version) == (1, 0)


def test_encode_refuses_unrepresentable_fields():
    r = make_rollout()
    with pytest.raises(TypeError):
        encode_rollout(Rollout(actor=True, version=0, obs=r.obs, actions=r.actions, logp=r.logp,
                               dones=r.dones, window_idx=r.window_idx, eps=r.eps, last_obs=r.last_obs,
                               episode_lengths=r.episode_lengths))
    with pytest.raises(TypeError):   # float window indices would be silently truncated
        encode_rollout(Rollout(actor=0, version=0, obs=r.obs, actions=r.actions, logp=r.logp,
                               dones=r.dones, window_idx=r.window_idx.astype(np.float64), eps=r.eps,
                               last_obs=r.last_obs, episode_lengths=r.episode_lengths))


# ---------------------------------------------------------------------------- one test per reason

def _schema_1():     # the layout before truncated/final_obs
    m = as_dict(); m["schema"] = 1; return pack(m)


def _truncated_not_done():
    tr = make_rollout().truncated.copy(); tr[0, 0] = True
    m = set_array(as_dict(), "truncated", tr)
    return pack(set_array(m, "final_obs", np.zeros((3, OD), np.float32)))


def _final_obs_rows():
    return pack(set_array(as_dict(), "final_obs", np.zeros((1, OD), np.float32)))


def _final_obs_nan():
    f = make_rollout().final_obs.copy(); f[1, 3] = np.nan
    return pack(set_array(as_dict(), "final_obs", f))


def _truncated_byte_2():
    m = as_dict(); data = bytearray(m["arrays"]["truncated"]["data"]); data[0] = 2
    m["arrays"]["truncated"]["data"] = bytes(data); return pack(m)


def _extra_key():
    m = as_dict(); m["extra"] = 1; return pack(m)


def _bool_actor():
    m = as_dict(); m["actor"] = True; return pack(m)


def _float64_obs():
    return pack(set_array(as_dict(), "obs", make_rollout().obs.astype(np.float64)))


def _shape_mismatch():   # obs_dim 9 where the spec says 10 (data length consistent with shape)
    return pack(set_array(as_dict(), "obs", np.zeros((T, B, OD - 1), np.float32)))


def _data_length_mismatch():
    m = as_dict(); m["arrays"]["logp"]["data"] = m["arrays"]["logp"]["data"][:-4]; return pack(m)


def _nan_logp():
    lp = make_rollout().logp.copy(); lp[2, 1] = np.nan
    return pack(set_array(as_dict(), "logp", lp))


def _inf_obs():
    obs = make_rollout().obs.copy(); obs[0, 2, 5] = np.inf
    return pack(set_array(as_dict(), "obs", obs))


def _actor_eq_num_actors():
    m = as_dict(); m["actor"] = NUM_ACTORS; return pack(m)


def _version_gt_current():
    m = as_dict(); m["version"] = CURRENT + 1; return pack(m)


def _negative_window():
    w = make_rollout().window_idx.copy(); w[3, 0] = -1
    return pack(set_array(as_dict(), "window_idx", w))


def _absurd(name, value, where=(0, 1)):
    def make():
        a = getattr(make_rollout(), name).copy()
        a[where] = value
        return pack(set_array(as_dict(), name, a))
    return make


CASES = {
    "garbage bytes": (lambda: b"\xc1\x00 definitely not msgpack", "garbage"),
    "truncated": (lambda: encode_rollout(make_rollout())[:-7], "garbage"),
    "top level list": (lambda: pack([1, 2, 3]), "garbage"),
    "trailing bytes": (lambda: encode_rollout(make_rollout()) + b"\x00", "garbage"),
    "wrong schema": (_schema_1, "schema_version"),
    "truncated where not done": (_truncated_not_done, "shape"),
    "final_obs rows != truncated": (_final_obs_rows, "shape"),
    "nan in final_obs": (_final_obs_nan, "nonfinite"),
    "truncated byte 2": (_truncated_byte_2, "dtype"),
    "extra key": (_extra_key, "keys"),
    "bool actor": (_bool_actor, "types"),
    "float64 obs": (_float64_obs, "dtype"),
    "shape mismatch": (_shape_mismatch, "shape"),
    "data length mismatch": (_data_length_mismatch, "shape"),
    "nan in logp": (_nan_logp, "nonfinite"),
    "inf in obs": (_inf_obs, "nonfinite"),
    "actor == num_actors": (_actor_eq_num_actors, "unknown_actor"),
    "version > current": (_version_gt_current, "bad_version"),
    "negative window": (_negative_window, "bad_window"),
    "obs 3e38": (_absurd("obs", 3e38, (0, 1, 2)), "implausible"),
    "obs -1e20": (_absurd("obs", -1e20, (2, 0, 0)), "implausible"),
    "actions 3e38": (_absurd("actions", 3e38, (1, 1, 0)), "implausible"),
    "logp -3e38": (_absurd("logp", -3e38), "implausible"),
    "logp +1e6": (_absurd("logp", 1e6), "implausible"),
    "eps 3e38": (_absurd("eps", 3e38, (0, 0, 1)), "implausible"),
    "last_obs 3e38": (_absurd("last_obs", 3e38, (1, 3)), "implausible"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_each_bad_message_is_rejected_with_its_reason(case):
    make, reason = CASES[case]
    assert reason_of(make()) == reason


def test_every_reason_is_covered():
    covered = {reason for _, reason in CASES.values()} | {"oversize"}
    assert covered == set(REJECT_REASONS)


def test_oversize_is_checked_before_parsing():
    buf = encode_rollout(make_rollout())
    small = WireSpec(obs_dim=OD, act_dim=AD, latent_dim=LD, num_actors=NUM_ACTORS,
                     num_windows=NUM_WINDOWS, max_bytes=len(buf) - 1)
    assert reason_of(buf, small) == "oversize"
    assert reason_of(b"\xc1" * 2000, small) == "oversize"   # garbage, but too long first
    exact = WireSpec(obs_dim=OD, act_dim=AD, latent_dim=LD, num_actors=NUM_ACTORS,
                     num_windows=NUM_WINDOWS, max_bytes=len(buf))
    decode_rollout(buf, exact, current_version=CURRENT)     # the limit itself is allowed


def test_valid_message_passes_the_same_checks():
    # guards the cases above: the undamaged message decodes under the same spec and version
    decode_rollout(encode_rollout(make_rollout()), SPEC, current_version=CURRENT)
    decode_rollout(encode_rollout(make_rollout(actor=NUM_ACTORS - 1, version=CURRENT)), SPEC,
                   current_version=CURRENT)


def _mutated(fn) -> bytes:
    m = as_dict(); fn(m); return pack(m)


MORE = [
    (lambda m: m.pop("schema"), "schema_version"),
    (lambda m: m.update(schema=True), "schema_version"),
    (lambda m: m.pop("version"), "keys"),
    (lambda m: m.update(kind="weights"), "keys"),
    (lambda m: m["arrays"].pop("eps"), "keys"),
    (lambda m: m["arrays"]["obs"].update(order="F"), "keys"),
    (lambda m: m.update(version=1.0), "types"),
    (lambda m: m.update(arrays=[1]), "types"),
    (lambda m: m["arrays"].update(logp=b"raw"), "types"),
    (lambda m: m["arrays"]["logp"].update(dtype=4), "types"),
    (lambda m: m["arrays"]["logp"].update(shape=[T, -B]), "types"),
    (lambda m: m["arrays"]["logp"].update(shape=[T, True]), "types"),
    (lambda m: m["arrays"]["logp"].update(data="text"), "types"),
    (lambda m: m["arrays"]["window_idx"].update(dtype=">i8"), "dtype"),
    (lambda m: m["arrays"]["dones"].update(dtype="|O"), "dtype"),
    (lambda m: m["arrays"]["dones"].update(data=b"\x02" * (T * B)), "dtype"),
    (lambda m: m["arrays"]["logp"].update(shape=[T * B]), "shape"),
    (lambda m: m["arrays"]["last_obs"].update(shape=[OD, B]), "shape"),
    (lambda m: m["arrays"]["episode_lengths"].update(shape=[1], data=b"\x01" + b"\x00" * 7), "shape"),
    (lambda m: m.update(actor=-1), "unknown_actor"),
    (lambda m: m.update(version=-1), "bad_version"),
    (lambda m: set_array(m, "episode_lengths", np.array([2, 0, 5], np.int64)), "bad_window"),
    (lambda m: set_array(m, "window_idx", np.full((T, B), NUM_WINDOWS, np.int64)), "bad_window"),
]


@pytest.mark.parametrize("i", range(len(MORE)))
def test_more_rejections(i):
    fn, reason = MORE[i]
    assert reason_of(_mutated(fn)) == reason


def test_horizon_and_env_limits():
    spec = WireSpec(obs_dim=OD, act_dim=AD, latent_dim=LD, num_actors=NUM_ACTORS,
                    num_windows=NUM_WINDOWS, max_horizon=T - 1, max_envs=B)
    assert reason_of(encode_rollout(make_rollout()), spec) == "shape"
    spec = WireSpec(obs_dim=OD, act_dim=AD, latent_dim=LD, num_actors=NUM_ACTORS,
                    num_windows=NUM_WINDOWS, max_horizon=T, max_envs=B - 1)
    assert reason_of(encode_rollout(make_rollout()), spec) == "shape"
    m = as_dict()   # T = 0: every (T, ...) array empty and consistent, still refused
    for name in ("obs", "actions", "logp", "dones", "window_idx", "eps"):
        e = m["arrays"][name]
        e["shape"][0] = 0
        e["data"] = b""
    set_array(m, "episode_lengths", np.zeros(0, np.int64))
    assert reason_of(pack(m)) == "shape"


def test_first_failing_check_wins():
    m = as_dict()
    m["actor"] = NUM_ACTORS          # unknown_actor ...
    m["version"] = CURRENT + 5       # ... and bad_version ...
    m["arrays"]["logp"]["dtype"] = "<f8"   # ... but dtype comes first
    assert reason_of(pack(m)) == "dtype"


# ---------------------------------------------------------------------------- no unsafe decoding

def test_msgpack_ext_types_are_rejected():
    m = as_dict(); m["actor"] = msgpack.ExtType(42, b"\x80\x04K\x01.")
    assert reason_of(pack(m)) in ("garbage", "types")
    with pytest.raises(WireError, match="extension type 42"):   # refused by the ext_hook itself
        decode_rollout(pack(m), SPEC, current_version=CURRENT)
    m = as_dict(); m["arrays"]["obs"]["data"] = msgpack.ExtType(1, b"x" * 64)
    assert reason_of(pack(m)) in ("garbage", "types")
    # the timestamp extension (-1) bypasses ext_hook in msgpack; the type checks still catch it
    m = as_dict(); m["version"] = msgpack.Timestamp(5)
    assert reason_of(pack(m)) == "types"
    assert reason_of(pack(msgpack.ExtType(3, b"abc"))) in ("garbage", "types")


def test_module_never_uses_pickle(monkeypatch):
    src = inspect.getsource(wire)
    assert "pickle" not in src.lower()
    tree = ast.parse(src)
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module}
    assert not imported & {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "marshal", "shelve"}

    def boom(*a, **k):
        raise AssertionError("deserializer called during decode")

    for name in ("loads", "load", "Unpickler"):
        monkeypatch.setattr(pickle, name, boom)
    monkeypatch.setattr(np, "load", boom)
    r = make_rollout()
    d = decode_rollout(encode_rollout(r), SPEC, current_version=CURRENT)
    np.testing.assert_array_equal(d.obs, r.obs)


# ---------------------------------------------------------------------------- spec, errors, counter

def test_wire_spec_is_keyword_only_and_validated():
    with pytest.raises(TypeError):
        WireSpec(OD, AD, LD, NUM_ACTORS, NUM_WINDOWS)
    with pytest.raises(ValueError):
        WireSpec(obs_dim=0, act_dim=AD, latent_dim=LD, num_actors=1, num_windows=1)
    with pytest.raises(TypeError):
        WireSpec(obs_dim=OD, act_dim=AD, latent_dim=LD, num_actors=True, num_windows=1)
    with pytest.raises(ValueError):
        WireSpec(obs_dim=OD, act_dim=AD, latent_dim=LD, num_actors=1, num_windows=1, max_bytes=0)
    assert SPEC.max_bytes == 64 * 2**20 and SPEC.max_horizon == 100_000 and SPEC.max_envs == 65_536


def test_wire_error_reasons():
    e = WireError("shape", "obs is wrong")
    assert isinstance(e, ValueError) and e.reason == "shape" and "obs is wrong" in str(e)
    with pytest.raises(ValueError):
        WireError("nope", "x")


def test_reject_counter_counts_per_reason_across_threads():
    c = RejectCounter()
    assert c.total == 0 and c.counts() == dict.fromkeys(REJECT_REASONS, 0)
    c.add("garbage"); c.add("garbage"); c.add("shape")
    assert c.counts()["garbage"] == 2 and c.counts()["shape"] == 1 and c.total == 3
    snap = c.counts(); snap["garbage"] = 100
    assert c.counts()["garbage"] == 2   # counts() is a copy
    with pytest.raises(ValueError):
        c.add("not_a_reason")

    def work():
        for _ in range(500):
            c.add("keys")

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c.counts()["keys"] == 2000 and c.total == 2003


def test_counter_with_decode_loop():
    c = RejectCounter()
    msgs = [encode_rollout(make_rollout()), b"\x00junk", _nan_logp(), _extra_key(), _nan_logp()]
    ok = 0
    for buf in msgs:
        try:
            decode_rollout(buf, SPEC, current_version=CURRENT)
            ok += 1
        except WireError as e:
            c.add(e.reason)
    assert ok == 1 and c.total == 4
    assert {k: v for k, v in c.counts().items() if v} == {"garbage": 1, "nonfinite": 2, "keys": 1}


def test_prior_coded_window_only_where_the_run_draws_from_the_prior():
    """window_idx -1 (PRIOR_WINDOW) marks a prior-coded episode, -2 (BETWEEN_WINDOW) a
    between-coded one: each valid only when the spec says the run has them; -3 never."""
    from dataclasses import replace

    from common.trajectory import PRIOR_WINDOW
    msg = _negative_window()                      # one step with window -1
    assert reason_of(msg) == "bad_window"
    with_prior = replace(SPEC, prior_codes=True)
    r = decode_rollout(msg, with_prior, current_version=CURRENT)
    assert int(r.window_idx.min()) == PRIOR_WINDOW
    w = make_rollout().window_idx.copy()
    w[0, 0] = -2
    with pytest.raises(WireError) as e:
        decode_rollout(pack(set_array(as_dict(), "window_idx", w)), with_prior, current_version=CURRENT)
    assert e.value.reason == "bad_window"
    with_between = replace(SPEC, between_codes=True)
    assert decode_rollout(pack(set_array(as_dict(), "window_idx", w)), with_between,
                          current_version=CURRENT).window_idx[0, 0] == -2
    assert reason_of(msg, with_between) == "bad_window"          # -1 is not a between code
    w[0, 0] = -3
    with pytest.raises(WireError) as e:
        decode_rollout(pack(set_array(as_dict(), "window_idx", w)), replace(with_prior, between_codes=True),
                       current_version=CURRENT)
    assert e.value.reason == "bad_window"
    with pytest.raises(TypeError, match="prior_codes"):
        replace(SPEC, prior_codes=1)
