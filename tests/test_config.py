"""Config loading, overrides and validation (SPEC §4): every error names the offending key."""
import math
import pickle

import pytest

from warpfiber.config import (
    Config, ConfigError, describe_keys, load_config, load_config_text, parse_override,
)


def raises_key(key, text="", overrides=()):
    """Assert loading fails with a ConfigError whose .key and message name ``key``."""
    with pytest.raises(ConfigError) as info:
        load_config_text(text, overrides)
    assert info.value.key == key
    assert key.split(".")[-1] in str(info.value)
    return str(info.value)


def test_defaults_are_paper_reference():
    c = load_config()
    assert c == Config()
    assert (c.bed.length, c.bed.height, c.bed.polydispersity) == (200.0, 50.0, 0.1)
    assert c.bed.density == pytest.approx(6 / math.pi)
    assert (c.fiber.depth, c.fiber.length, c.fiber.diameter, c.fiber.eta) == (22.0, 20.5, 0.5, 0.1)
    assert c.fiber.n_segments == 40
    assert c.fiber.segment_length == pytest.approx(0.5005)
    assert c.time.dt == 2e-6 and c.contact.young == 5e7 and c.contact.gamma is None
    assert (c.drag.velocity, c.drag.distance, c.drag.steady_from) == (0.5, 60.0, 40.0)
    assert str(c.out_path) == "reference.h5"


def test_file_and_overrides(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text('[run]\nname = "x"\nseed = 3\n[fiber]\neta = 1\nangle = 45\n[time]\ndt = "auto"\n')
    c = load_config(p, ["fiber.eta=1e-2", "run.device=cuda:1", "run.name=2024", "bed.height=60"])
    assert c.fiber.eta == 0.01 and isinstance(c.fiber.eta, float)
    assert c.fiber.angle == 45.0 and c.run.seed == 3 and c.time.dt == "auto"
    assert c.run.device == "cuda:1" and c.run.name == "2024" and c.bed.height == 60.0
    assert c.out_path.name == "2024.h5"
    assert load_config(p, ["run.out=runs/o.h5"]).out_path.as_posix() == "runs/o.h5"


def test_parse_override():
    assert parse_override("fiber.eta=1e-2") == ("fiber", "eta", 0.01)
    assert parse_override(" run.device = cuda ") == ("run", "device", "cuda")
    assert parse_override("fiber.rigid=true") == ("fiber", "rigid", True)
    assert parse_override('run.name="a b"') == ("run", "name", "a b")
    for bad in ["fiber.eta", "eta=1", "a.b.c=1", "=1", ".eta=1"]:
        with pytest.raises(ConfigError):
            parse_override(bad)


def test_to_toml_round_trips():
    c = load_config_text("", ["fiber.kind=disk", "contact.gamma=0.3", "run.name=we\"ird\\\tname",
                              "time.dt=auto", "fiber.rigid=true", "bed.top_pressure=2"])
    assert load_config_text(c.to_toml()) == c
    assert load_config_text(Config().to_toml()) == Config()
    d = c.to_dict()
    assert d["contact"]["gamma"] == 0.3 and d["fiber"]["kind"] == "disk"


def test_replace():
    c = Config().replace(**{"fiber.eta": 1, "run.seed": 2})
    assert c.fiber.eta == 1.0 and c.run.seed == 2
    g = c.replace(**{"contact.gamma": 0.5})
    assert g.contact.gamma == 0.5
    assert g.replace(**{"contact.damping_ratio": 0.2}).contact.gamma is None
    assert g.replace(**{"contact.gamma": None}).contact.gamma is None
    with pytest.raises(ConfigError) as e:
        c.replace(**{"fiber.eta": -1})
    assert e.value.key == "fiber.eta"
    with pytest.raises(ConfigError) as e:
        c.replace(**{"fiber.etaa": 1})
    assert e.value.key == "fiber.etaa"


def test_unknown_key_and_section():
    msg = raises_key("bed.lenght", "[bed]\nlenght = 3\n")
    assert "allowed: length, height" in msg
    msg = raises_key("fibre", "[fibre]\neta = 1\n")
    assert msg.startswith("[fibre]: unknown section") and "fiber" in msg
    raises_key("fiber.etaa", overrides=["fiber.etaa=1"])
    raises_key("fibre", overrides=["fibre.eta=1"])


def test_wrong_types():
    assert "must be a number > 0, got -1" in raises_key("fiber.eta", "[fiber]\neta = -1\n")
    raises_key("fiber.eta", '[fiber]\neta = "big"\n')
    raises_key("bed.length", "[bed]\nlength = true\n")   # bool is not a number
    raises_key("run.seed", "[run]\nseed = 1.5\n")
    raises_key("run.seed", overrides=["run.seed=-1"])
    raises_key("fiber.rigid", "[fiber]\nrigid = 1\n")
    raises_key("fiber.kind", '[fiber]\nkind = "rod"\n')
    raises_key("run.device", overrides=["run.device=gpu"])
    raises_key("bed.polydispersity", "[bed]\npolydispersity = 0.5\n")
    raises_key("contact.skin", "[contact]\nskin = 1\n")
    raises_key("bed.length", "[bed]\nlength = -200\n")   # negative length
    raises_key("bed.height", overrides=["bed.height=inf"])
    assert "from override" in raises_key("fiber.eta", overrides=["fiber.eta=-1"])


def test_dt():
    assert load_config_text('[time]\ndt = "auto"\n').time.dt == "auto"
    assert load_config_text("", ["time.dt=2e-5"]).time.dt == 2e-5
    raises_key("time.dt", '[time]\ndt = "fast"\n')
    raises_key("time.dt", overrides=["time.dt=0"])


def test_fiber_geometry_checks():
    msg = raises_key("fiber.depth", "[fiber]\ndepth = 45\n")       # deeper than the bed
    assert "10.5 < depth < 39.5" in msg
    raises_key("fiber.depth", "[fiber]\ndepth = 5\n")               # sticks out of the surface
    load_config_text("[fiber]\ndepth = 5\nangle = 0\n")             # horizontal fits
    raises_key("fiber.length", "[fiber]\nlength = 120\nangle = 0\n")  # longer than the box
    raises_key("fiber.length", "[fiber]\nlength = 0.6\n")           # < 1 segment
    raises_key("fiber.disk_diameter", "[fiber]\nkind = 'disk'\ndisk_diameter = 110\ndepth = 100\n"
               "[bed]\nheight = 500\n")
    assert load_config_text("[fiber]\nkind = 'disk'\n").fiber.kind == "disk"


def test_cross_key_checks():
    raises_key("drag.steady_from", "[drag]\nsteady_from = 60\n")
    raises_key("drag.steady_from", overrides=["drag.distance=30"])
    raises_key("output.sample_every", "[output]\nsample_every = 61\n")
    raises_key("contact.gamma", "[contact]\ngamma = 0.3\ndamping_ratio = 0.3\n")
    raises_key("contact.gamma", overrides=["contact.gamma=0.3", "contact.damping_ratio=0.2"])
    # an override of one supersedes the other given in the file
    assert load_config_text("[contact]\ndamping_ratio = 0.2\n",
                            ["contact.gamma=1"]).contact.gamma == 1.0
    assert load_config_text("[contact]\ngamma = 1\n",
                            ["contact.damping_ratio=0.2"]).contact.gamma is None


def test_malformed_override_and_toml():
    with pytest.raises(ConfigError) as e:
        load_config_text("", ["fiber.eta"])
    assert "fiber.eta" in str(e.value) and "malformed" in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_config_text("[bed\n", source="x.toml")
    assert e.value.key == "x.toml"
    with pytest.raises(ConfigError):
        load_config("/nonexistent/x.toml")


def test_bed_key():
    c = Config()
    k = c.bed_key()
    assert len(k) == 16 and int(k, 16) >= 0
    assert c.replace(**{"bed.height": 60}).bed_key() != k
    assert c.replace(**{"run.seed": 1}).bed_key() != k
    assert c.replace(**{"time.safety": 0.2}).bed_key() != k  # the preparation step is safety x critical
    for change in [{"time.dt": "auto"}, {"time.dt": 2e-5}, {"fiber.eta": 1.0}, {"drag.velocity": 1.0}, {"run.name": "other"},
                   {"output.sample_every": 0.1}, {"run.device": "cpu"}]:
        assert c.replace(**change).bed_key() == k


def test_error_pickles_and_docs():
    e = pickle.loads(pickle.dumps(ConfigError("fiber.eta", "bad")))
    assert e.key == "fiber.eta" and str(e) == "fiber.eta: bad"
    table = describe_keys()
    assert table.startswith("| section | key |") and "| fiber | `eta` |" in table
    assert table.count("\n") == 2 + sum(len(v) for v in Config().to_dict().values())


def test_config_differences_name_what_changes_a_result():
    """`Config.differences`: the keys whose values differ, run.seed among them (another bed), but
    not run.name, run.out or run.device (where a run is and what it is called)."""
    a = load_config(None)
    b = a.replace(**{"run.name": "x", "run.out": "x.h5", "run.device": "cpu", "run.seed": 3, "fiber.eta": 1.0})
    assert a.differences(b) == ["run.seed", "fiber.eta"] and b.differences(a) == ["run.seed", "fiber.eta"]
    assert a.differences(a) == []
