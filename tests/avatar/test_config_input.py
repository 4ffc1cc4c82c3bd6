"""Avatar settings from YAML and --set: typed without silent coercion, bounded, one-line errors."""

from __future__ import annotations

import pytest

from fite.avatar import config as C
from fite.errors import ConfigError
from fite.testing import avatar_config


@pytest.mark.parametrize("item, match", [
    ("epochs=2.7", "'epochs' is '2.7'; expected an integer"),
    ("predeform=5", "'predeform' is '5'; expected true or false"),
    ("lr=nan", "'lr' is 'nan'; expected a finite number"),
    ("lr=inf", "expected a finite number"),
    ("batch_size=0", "batch_size/epochs"),
    ("num_points=-1", "num_points"),
    ("nf=0", "positive widths"),
    ("lr=-1e-3", "lr/lr_geomfeat/fit_lr"),
    ("w_rgl=-1", "loss weights"),
    ("leg_angle_deg=400", "0 to 45 degrees"),
    ("decay_every=0", "decay_every"),
    ("posmap_size=100", "power of two"),
    ("epochs", "expected KEY=VALUE"),
    ("epoch=3", "did you mean 'epochs'"),
])
def test_bad_sets_are_refused(item, match):
    with pytest.raises(ConfigError, match=match):
        C.apply_sets(avatar_config(), [item])


def test_good_sets_keep_their_types():
    cfg = C.apply_sets(avatar_config(), ["epochs=3", "predeform=false", "lr=1e-3", "avatar.up_mode=upsample"])
    assert (cfg.epochs, cfg.predeform, cfg.lr, cfg.up_mode) == (3, False, 1e-3, "upsample")


@pytest.mark.parametrize("blob, match", [
    ({"epochs": 2.7}, "expected an integer"),
    ({"predeform": 5}, "expected true or false"),
    ({"epochs": True}, "expected an integer"),
    ({"lr": "fast"}, "expected a finite number"),
    ({"up_mode": 3}, "expected text"),
    ({3: 1}, "unknown key 3"),
    ([1, 2], "expected a mapping"),
])
def test_yaml_values_are_checked_as_typed(blob, match):
    with pytest.raises(ConfigError, match=match):
        C.from_dict(blob, base=avatar_config())
    assert C.from_dict({"epochs": 3, "lr": 1, "predeform": False}, base=avatar_config()).lr == 1.0


@pytest.mark.parametrize("text, match", [
    (None, "file not found"),
    ("- a\n- b\n", "expected a mapping of avatar settings"),
    ("epochs: [1\n", "not valid YAML"),
    ("\x00\x01binary", "not valid YAML"),
])
def test_config_files(tmp_path, text, match):
    path = tmp_path / "c.yaml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        C.read_yaml_mapping(path, "avatar settings")
    assert C.read_yaml_mapping(_written(tmp_path / "ok.yaml", "epochs: 3\n"), "x") == {"epochs": 3}
    assert C.read_yaml_mapping(_written(tmp_path / "empty.yaml", ""), "x") == {}


def _written(path, text):
    path.write_text(text)
    return path


# Property-based: any mapping or YAML text either gives a valid config or a ConfigError.
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_KEYS = st.sampled_from(["epochs", "lr", "predeform", "up_mode", "nf", "novelty_low", "posmap_size", "bogus"])
_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_subnormal=False),  # fite flushes denormals
                    st.text(max_size=12), st.lists(st.integers(), max_size=3))


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(_KEYS, _VALUES, max_size=4))
def test_any_mapping_is_a_config_or_a_config_error(blob):
    try:
        cfg = C.from_dict(blob, base=avatar_config())
    except ConfigError:
        return
    assert cfg.validate() is cfg


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_any_yaml_text_is_a_mapping_or_a_config_error(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("y") / "c.yaml"
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    try:
        blob = C.read_yaml_mapping(path, "avatar settings")
    except ConfigError:
        return
    assert isinstance(blob, dict)
