import pytest

from fusion.config import Config, dump_config, load_config
from fusion.errors import ConfigError


def test_defaults_round_trip(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(dump_config(Config()))
    assert load_config(p) == Config()


def test_unknown_key_is_rejected_with_its_path(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("preprocess:\n  imu:\n    lowpas: {enabled: true}\n")
    with pytest.raises(ConfigError, match=r"key 'preprocess.imu.lowpas': unknown key"):
        load_config(p)


def test_out_of_range_and_values(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("preprocess:\n  imu:\n    lowpass: {enabled: true, alpha: 1.5}\n")
    with pytest.raises(ConfigError, match="alpha"):
        load_config(p)
    p.write_text("sync:\n  max_offset_s: 0.3\n")
    assert load_config(p).sync.max_offset_s == 0.3
