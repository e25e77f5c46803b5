"""The TOML → frozen dataclass loader names the bad key and the allowed range."""

from dataclasses import dataclass, FrozenInstanceError

import pytest

from oralscan.drivers.config import ConfigError, from_dict, load_toml, param, to_dict


@dataclass(frozen=True)
class Inner:
    speed: float = param(0.05, lo=0.0, hi=0.25, lo_open=True, unit="m/s", doc="cap")
    gains: tuple[float, ...] = param((1.0, 2.0, 3.0), length=3, lo=0.0, doc="gains")
    count: int = param(3, lo=1, hi=10, doc="count")


@dataclass(frozen=True)
class Outer:
    inner: Inner = param(default_factory=Inner, doc="section")
    mode: str = param("twin", choices=("twin", "fr3"), doc="mode")
    flag: bool = param(False, doc="flag")


def test_defaults_and_override():
    cfg = from_dict(Outer, {"inner": {"speed": 0.1}, "mode": "fr3"})
    assert cfg.inner.speed == 0.1 and cfg.inner.count == 3 and cfg.mode == "fr3"
    with pytest.raises(FrozenInstanceError):
        cfg.mode = "twin"  # type: ignore[misc]
    assert from_dict(Outer, to_dict(cfg)) == cfg


@pytest.mark.parametrize("data, fragment", [
    ({"inner": {"speed": 0.3}}, "inner.speed = 0.3 is out of range"),
    ({"inner": {"speed": 0.0}}, "0.0 < value <= 0.25 (m/s)"),
    ({"inner": {"speed": float("nan")}}, "inner.speed = nan must be finite"),
    ({"inner": {"speed": "fast"}}, "inner.speed = 'fast' must be a number"),
    ({"inner": {"gains": [1.0, 2.0]}}, "inner.gains has 2 elements, expected 3"),
    ({"inner": {"gains": [1.0, -2.0, 3.0]}}, "inner.gains[1] = -2.0 is out of range"),
    ({"inner": {"count": 2.5}}, "inner.count = 2.5 must be an integer"),
    ({"mode": "sim"}, "mode = 'sim' is not allowed"),
    ({"flag": 1}, "flag = 1 must be true or false"),
    ({"inner": {"sped": 0.1}}, "unknown key(s) inner.sped"),
    ({"inner": 3}, "inner must be a table"),
])
def test_bad_values_name_the_key(data, fragment):
    with pytest.raises(ConfigError) as err:
        from_dict(Outer, data)
    assert fragment in str(err.value)


def test_load_toml_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_toml(Outer, tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("mode = [unclosed\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(Outer, bad)
    ok = tmp_path / "ok.toml"
    ok.write_text('[sec]\nmode = "fr3"\n[sec.inner]\ncount = 4\n')
    cfg = load_toml(Outer, ok, section="sec")
    assert cfg.mode == "fr3" and cfg.inner.count == 4
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[inner]\ncount = 40\n')
    with pytest.raises(ConfigError, match=r"wrong.toml: inner.count = 40"):
        load_toml(Outer, wrong)


def test_runtime_safety_section_is_safety_toml_under_the_files_own_keys(tmp_path, monkeypatch):
    """runtime/configs/safety.toml is the base layer of every runtime config's [safety]."""
    import shutil

    from oralscan.runtime import runtime_config as rc
    from oralscan.runtime.safety import DEFAULT_CONFIG_PATH, load_safety_config

    shipped = rc.load_runtime_config(rc.CONFIG_DIR / "fr3.toml")
    assert shipped.safety == load_safety_config()        # fr3.toml names no [safety] key of its own
    base = tmp_path / "safety.toml"
    shutil.copy(DEFAULT_CONFIG_PATH, base)
    base.write_text(base.read_text().replace("speed_max = 0.05", "speed_max = 0.04", 1))
    monkeypatch.setattr(rc, "SAFETY_BASE_PATH", base)
    twin = rc.load_runtime_config()
    assert twin.safety.tcp.speed_max == 0.04                           # from the base layer
    assert twin.safety.staleness == rc.load_runtime_config().safety.staleness  # twin.toml's own keys
    own = tmp_path / "rt.toml"
    own.write_text((rc.CONFIG_DIR / "twin.toml").read_text() + "\n[safety.tcp]\nspeed_max = 0.03\n")
    assert rc.load_runtime_config(own).safety.tcp.speed_max == 0.03    # the file's key wins
    base.write_text("[safety.tcp]\nspeed_max = -1.0\n")
    with pytest.raises(ConfigError, match="speed_max"):
        rc.load_runtime_config()
