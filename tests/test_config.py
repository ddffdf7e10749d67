"""common/config.py: paper defaults, TOML loading, overrides, validation, round trip."""

import dataclasses
import re
import tomllib

import pytest

from common.config import AREA_TITLES, AREAS, ConfigError, TrainConfig, describe_keys, keys_by_area


def names_key(exc_info, key):
    """The error message names ``key`` as a whole word (``lr`` must not match ``value_lr``)."""
    msg = str(exc_info.value)
    assert re.search(rf"(?<![A-Za-z0-9_]){re.escape(key)}(?![A-Za-z0-9_])", msg), msg
    return msg


def write(tmp_path, text, name="cfg.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# ---------------------------------------------------------------------------- defaults

PAPER = {
    "lr": 1e-4, "epochs": 4, "minibatch": 64, "clip": 0.2, "gamma": 0.99, "gae_lambda": 0.95,
    "horizon": 128, "actors": 8, "latent_dim": 2, "kl_coef": 0.005, "ent_coef": 0.001,
    "vae_coef": 1.0, "sia_coef": 0.5, "iterations": 3000, "hidden": 128,
}


@pytest.mark.parametrize("key", sorted(PAPER))
def test_defaults_are_the_papers(key):
    cfg = TrainConfig()
    assert getattr(cfg, key) == PAPER[key]
    assert type(getattr(cfg, key)) is type(PAPER[key])


def test_load_without_anything_is_the_defaults():
    assert TrainConfig.load() == TrainConfig()
    assert TrainConfig.load(None, []) == TrainConfig()


def test_batch_size_and_describe_keys():
    cfg = TrainConfig.load(overrides=["actors=3", "envs_per_actor=5", "horizon=7"])
    assert cfg.batch_size == 105
    text = describe_keys()
    for f in dataclasses.fields(TrainConfig):
        assert f"  {f.name} = " in text


def test_every_key_has_exactly_one_area():
    assert len(set(AREAS)) == len(AREAS) and set(AREA_TITLES) == set(AREAS)
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    for f in dataclasses.fields(TrainConfig):
        assert f.metadata.get("area") in AREAS, f.name
    grouped = keys_by_area()
    assert tuple(grouped) == AREAS
    assert all(grouped[area] for area in AREAS)                      # no empty area
    assert sorted(n for keys in grouped.values() for n in keys) == sorted(names)


def test_describe_keys_lists_each_key_once_under_its_area_heading():
    text = describe_keys()
    headings = [line for line in text.splitlines() if line.startswith("[")]
    assert headings == [f"[{area}] {AREA_TITLES[area]}" for area in AREAS]
    area_of = {f.name: f.metadata["area"] for f in dataclasses.fields(TrainConfig)}
    seen: dict[str, str] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("["):
            current = line[1:line.index("]")]
            continue
        m = re.match(r"^  ([a-z_0-9]+) = ", line)
        if m:
            name = m.group(1)
            assert name not in seen, f"{name} listed twice"
            seen[name] = current
    assert seen == area_of


def test_area_is_required_and_checked():
    from common.config import _f
    with pytest.raises(TypeError):
        _f(1, "doc")                                                  # no area
    with pytest.raises(ValueError, match="area"):
        _f(1, "doc", area="ppo")


# ---------------------------------------------------------------------------- TOML loading


def test_toml_flat_keys(tmp_path):
    p = write(tmp_path, 'lr = 3e-4\nepochs = 7\ndiscriminator = "gail"\nnormalize_advantages = false\n')
    cfg = TrainConfig.load(p)
    assert cfg.lr == 3e-4 and cfg.epochs == 7
    assert cfg.discriminator == "gail" and cfg.normalize_advantages is False
    assert cfg.clip == 0.2  # untouched keys keep their default


def test_toml_keys_grouped_under_tables(tmp_path):
    p = write(tmp_path, 'seed = 5\n\n[ppo]\nclip = 0.1\nepochs = 2\n\n[disc]\ndiscriminator = "gail"\n'
                        '\n[nets.sizes]\nhidden = 64\n')
    cfg = TrainConfig.load(str(p))  # str paths work too
    assert (cfg.seed, cfg.clip, cfg.epochs, cfg.discriminator, cfg.hidden) == (5, 0.1, 2, "gail", 64)


def test_toml_int_for_float_key_becomes_float(tmp_path):
    cfg = TrainConfig.load(write(tmp_path, "vae_coef = 2\nclip = 1\n"))
    assert cfg.vae_coef == 2.0 and type(cfg.vae_coef) is float
    assert type(cfg.clip) is float


def test_toml_integral_float_for_int_key_is_accepted(tmp_path):
    cfg = TrainConfig.load(write(tmp_path, "iterations = 20.0\n"))
    assert cfg.iterations == 20 and type(cfg.iterations) is int


def test_from_mapping_flattens_tables():
    cfg = TrainConfig.from_mapping({"ppo": {"clip": 0.3}, "seed": 2})
    assert cfg.clip == 0.3 and cfg.seed == 2


# ---------------------------------------------------------------------------- overrides


def test_set_overrides_beat_the_file(tmp_path):
    p = write(tmp_path, "lr = 0.001\nepochs = 2\n[ppo]\nclip = 0.1\n")
    cfg = TrainConfig.load(p, ["lr=0.002", "clip = 0.3", "epochs=9"])
    assert (cfg.lr, cfg.clip, cfg.epochs) == (0.002, 0.3, 9)


def test_later_set_beats_earlier_set():
    assert TrainConfig.load(overrides=["seed=1", "seed=2"]).seed == 2


def test_cli_flags_between_file_and_set(tmp_path):
    p = write(tmp_path, "seed = 1\niterations = 10\nhorizon = 64\n")
    # None means "flag not given": the file's value stays
    cfg = TrainConfig.load(p, ["horizon=32"], seed=7, iterations=None, horizon=16)
    assert cfg.seed == 7          # cli beats file
    assert cfg.iterations == 10   # None cli ignored
    assert cfg.horizon == 32      # --set beats cli


def test_set_string_values_quoted_and_bare():
    assert TrainConfig.load(overrides=["env=traffic"]).env == "traffic"
    assert TrainConfig.load(overrides=["env='traffic'"]).env == "traffic"
    assert TrainConfig.load(overrides=['env="demos/x.npz"']).env == "demos/x.npz"
    assert TrainConfig.load(overrides=["runtime=inline"]).runtime == "inline"


def test_set_keeps_a_string_key_as_text_even_when_it_reads_as_a_number():
    assert TrainConfig.load(overrides=["env=maze3", "encoder_hide=1"]).encoder_hide == "1"
    assert TrainConfig.load(overrides=["env=maze3", "encoder_hide='0, 2'"]).encoder_hide == "0, 2"
    assert TrainConfig.load(overrides=["iterations=12"]).iterations == 12      # other types still parse


@pytest.mark.parametrize("raw,expected", [("false", False), ("true", True), ("False", False),
                                          ("TRUE", True)])
def test_set_bool_parsing(raw, expected):
    cfg = TrainConfig.load(overrides=[f"normalize_advantages={raw}", f"eval_deterministic={raw}"])
    assert cfg.normalize_advantages is expected
    assert cfg.eval_deterministic is expected


@pytest.mark.parametrize("raw", ["yes", "1", "0", "'true'"])
def test_set_bool_rejects_non_bools(raw):
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(overrides=[f"normalize_advantages={raw}"])
    names_key(e, "normalize_advantages")


@pytest.mark.parametrize("item", ["lr", "=3", "  =3"])
def test_set_without_key_value_form(item):
    with pytest.raises(ConfigError, match="key=value"):
        TrainConfig.load(overrides=[item])


# ---------------------------------------------------------------------------- unknown / bad


def test_unknown_key_in_set_is_named():
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(overrides=["learning_rate=0.1"])
    names_key(e, "learning_rate")


def test_unknown_key_in_file_table_is_named(tmp_path):
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(write(tmp_path, "[ppo]\nclip = 0.1\nclipp = 0.2\n"))
    names_key(e, "clipp")


@pytest.mark.parametrize("item,key", [
    ("lr=-0.001", "lr"),
    ("lr=0", "lr"),                      # lr range is open at 0
    ("clip=0", "clip"),
    ("clip=1.5", "clip"),
    ("gamma=1.01", "gamma"),
    ("discriminator=foo", "discriminator"),
    ("runtime=mpi", "runtime"),
    ("iterations=1.5", "iterations"),
    ("iterations=0", "iterations"),
    ("horizon=abc", "horizon"),
    ("actors=true", "actors"),           # a bool is not an int
    ("lr=fast", "lr"),
    ("lr=inf", "lr"),
    ("lr=nan", "lr"),
    ("latent_dim=65", "latent_dim"),
    ("sia_margin=0", "sia_margin"),
    ("minibatch=2000", "minibatch"),     # default batch is 8 * 1 * 128 = 1024
    ("env=''", "env"),
    ("env=5", "env"),                    # read as text: not a task
])
def test_bad_set_values_raise_naming_the_key(item, key):
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(overrides=[item])
    names_key(e, key)


@pytest.mark.parametrize("text,key", [
    ('horizon = "128"\n', "horizon"),    # a string for an int
    ("lr = -1e-4\n", "lr"),
    ("[ppo]\nclip = 0.0\n", "clip"),
    ('discriminator = "foo"\n', "discriminator"),
    ("iterations = 1.5\n", "iterations"),
    ('lr = "0.001"\n', "lr"),            # a string for a float
    ("normalize_advantages = 1\n", "normalize_advantages"),
    ("discriminator = 1\n", "discriminator"),
])
def test_bad_file_values_raise_naming_the_key(tmp_path, text, key):
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(write(tmp_path, text))
    names_key(e, key)


def test_minibatch_vs_batch_boundary():
    # batch = actors * envs_per_actor * horizon = 2 * 3 * 4 = 24
    base = ["actors=2", "envs_per_actor=3", "horizon=4"]
    assert TrainConfig.load(overrides=base + ["minibatch=24"]).minibatch == 24
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(overrides=base + ["minibatch=25"])
    names_key(e, "minibatch")


def test_log_std_init_below_min_raises():
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(overrides=["log_std_min=-1", "log_std_init=-2"])
    names_key(e, "log_std_init")


def test_boundaries_that_are_allowed():
    cfg = TrainConfig.load(overrides=["gamma=1", "gae_lambda=0", "clip=1", "ent_coef=0", "sia_coef=0"])
    assert (cfg.gamma, cfg.gae_lambda, cfg.clip, cfg.ent_coef, cfg.sia_coef) == (1.0, 0.0, 1.0, 0.0, 0.0)


def test_direct_construction_validates_ranges():
    with pytest.raises(ConfigError) as e:
        TrainConfig(clip=0.0)
    names_key(e, "clip")
    with pytest.raises(ConfigError) as e:
        TrainConfig().replace(discriminator="foo")
    names_key(e, "discriminator")


# ---------------------------------------------------------------------------- file errors


def test_missing_file_names_the_path(tmp_path):
    p = tmp_path / "nope" / "missing.toml"
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(p)
    assert str(p) in str(e.value)


def test_invalid_toml_names_the_path(tmp_path):
    p = write(tmp_path, "lr = = 3\n[ppo\n", name="broken.toml")
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(p)
    assert str(p) in str(e.value)
    assert "TOML" in str(e.value)


def test_duplicate_key_inline_table_then_plain_raises(tmp_path):
    p = write(tmp_path, "ppo = { clip = 0.1 }\nclip = 0.3\n")
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(p)
    assert "given twice" in names_key(e, "clip")


@pytest.mark.parametrize("text", ["clip = 0.1\n[ppo]\nclip = 0.3\n", "[a]\nclip = 0.1\n[b]\nclip = 0.3\n",
                                  "[a.x]\nclip = 0.1\n[b.y]\nclip = 0.3\n"])
def test_duplicate_key_across_tables_raises(tmp_path, text):
    # tables only group keys: one name may appear once in the whole file
    with pytest.raises(ConfigError) as e:
        TrainConfig.load(write(tmp_path, text))
    assert "given twice" in names_key(e, "clip")


# ---------------------------------------------------------------------------- round trip / frozen


def test_to_toml_round_trips_defaults(tmp_path):
    cfg = TrainConfig()
    p = write(tmp_path, cfg.to_toml(), name="resolved.toml")
    assert TrainConfig.load(p) == cfg


def test_to_toml_round_trips_non_defaults(tmp_path):
    cfg = TrainConfig.load(overrides=[
        'env=C:\\data\\my "demos".npz', "lr=3.5e-05", "vail_beta_lr=1e-07", "discriminator=gail",
        "normalize_advantages=false", "eval_deterministic=false", "heldout_seed=123456789",
        "log_std_init=-1.25", "runtime=inline", "seed=42", "clip=0.15",
    ])
    assert cfg.env == 'C:\\data\\my "demos".npz'
    text = cfg.to_toml()
    parsed = tomllib.loads(text)
    assert set(parsed) == {f.name for f in dataclasses.fields(TrainConfig)}
    loaded = TrainConfig.load(write(tmp_path, text, name="resolved.toml"))
    assert loaded == cfg
    assert loaded.to_dict() == cfg.to_dict()
    assert loaded != TrainConfig()


def test_to_dict_has_every_field():
    d = TrainConfig().to_dict()
    assert d["lr"] == 1e-4 and d["discriminator"] == "vail"
    assert set(d) == {f.name for f in dataclasses.fields(TrainConfig)}


def test_config_is_frozen():
    cfg = TrainConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 0.5
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(cfg, "iterations", 1)
    assert cfg.lr == 1e-4 and cfg.iterations == 3000


def test_replace_returns_a_new_config():
    cfg = TrainConfig()
    other = cfg.replace(seed=9)
    assert other.seed == 9 and cfg.seed == 0 and other is not cfg


# ---------------------------------------------------------------------------- regressions


def test_direct_construction_checks_types():
    for bad in ({"iterations": 1.5}, {"iterations": "5"}, {"normalize_advantages": "no"}, {"lr": True}):
        with pytest.raises(ConfigError) as e:
            TrainConfig().replace(**bad)
        assert next(iter(bad)) in str(e.value)


def test_unreadable_config_paths_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match=str(tmp_path)):
        TrainConfig.load(tmp_path)                     # a directory
    p = tmp_path / "bin.toml"
    p.write_bytes(b'lr = "\xff\xfe"\n')
    with pytest.raises(ConfigError, match="bin.toml"):
        TrainConfig.load(p)


def test_control_characters_round_trip(tmp_path):
    cfg = TrainConfig(env="a\nb\t\"c\u00e9.npz")
    p = tmp_path / "r.toml"
    p.write_text(cfg.to_toml())
    assert TrainConfig.load(p) == cfg


def test_the_paper_preset_switches_off_exactly_what_mmgail_adds():
    """docs/paper.toml is the paper's model: it differs from the defaults in the keys the README
    names as mmgail's additions, and sets each to the paper's value."""
    from pathlib import Path
    paper = TrainConfig.load(Path(__file__).resolve().parents[1] / "docs" / "paper.toml")
    default = TrainConfig()
    differ = {k for k, v in paper.to_dict().items() if default.to_dict()[k] != v}
    assert differ == {"mmd_coef", "disc_lr", "corrective_coef"}
    assert paper.mmd_coef == 0.0 and paper.disc_lr == paper.lr == 1e-4 and paper.corrective_coef == 0.0


def test_task_defaults_apply_to_keys_the_user_leaves_out(tmp_path):
    """traffic's corrective term is off unless asked for; circle (and a user's file) keep the
    field default; an explicit value (--set, a file, a saved config) always wins."""
    from common.tasks import REGISTRY, task_defaults
    assert task_defaults("traffic") == {"corrective_coef": 0.0}
    assert TrainConfig().corrective_coef == 0.2
    assert TrainConfig.load(env="traffic").corrective_coef == 0.0
    assert TrainConfig.load(env="circle").corrective_coef == 0.2
    assert TrainConfig.load(env="my_demos.npz").corrective_coef == 0.2
    # a user's file starts each episode where its code's demonstration starts; no other task can
    assert task_defaults("my_demos.npz") == {"start_from_code": True}
    assert TrainConfig.load(env="my_demos.npz").start_from_code is True
    assert TrainConfig.load(env="my_demos.npz", overrides=["start_from_code=false"]).start_from_code is False
    assert TrainConfig.load(env="circle").start_from_code is False
    assert TrainConfig.load(None, ["env=traffic"]).corrective_coef == 0.0
    assert TrainConfig.load(env="traffic", overrides=["corrective_coef=0.2"]).corrective_coef == 0.2
    f = tmp_path / "t.toml"
    f.write_text('env = "traffic"\ncorrective_coef = 0.5\n')
    assert TrainConfig.load(f).corrective_coef == 0.5
    # a run's resolved config.toml reloads to itself (resume keeps what the run started with)
    for cfg in (TrainConfig.load(env="traffic"), TrainConfig.load(env="traffic", overrides=["corrective_coef=0.3"])):
        p = tmp_path / "config.toml"
        p.write_text(cfg.to_toml())
        assert TrainConfig.load(p) == cfg
    # a saved config that lacks a key predates it: the key takes the field's default, the behaviour
    # the run was made with, not the task default that came with or after it
    old = {k: v for k, v in TrainConfig.load(env="traffic").to_dict().items() if k != "corrective_coef"}
    assert TrainConfig.from_mapping(old).corrective_coef == 0.0
    assert TrainConfig.from_mapping(old, saved=True).corrective_coef == 0.2
    p = tmp_path / "config.toml"
    p.write_text("\n".join(line for line in TrainConfig.load(env="traffic").to_toml().splitlines()
                           if not line.startswith("corrective_coef")))
    assert TrainConfig.load(p).corrective_coef == 0.0
    assert TrainConfig.load(p, saved=True).corrective_coef == 0.2
    assert TrainConfig.load(p, ["corrective_coef=0.1"], saved=True).corrective_coef == 0.1
    # every task default names a real key with a value its checks accept
    for entry in REGISTRY.values():
        TrainConfig.from_mapping({"env": entry.usage.replace("PATH", "x").replace("[:ID]", ""), **dict(entry.defaults)})
    assert "corrective_coef = 0.2; traffic: 0.0" in describe_keys()
