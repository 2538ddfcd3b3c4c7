"""Config validation: every bad value is a clear error that names the field."""

import pytest
from lerobot.configs import FeatureType, PolicyFeature

from helpers import tiny_config
from lerobot_cot.configuration_cot import CotConfig
from lerobot_cot.modeling_cot import CotPolicy


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("coupling", "sinkhorn", r"`coupling` must be one of \['independent', 'ot', 'cot'\]"),
        ("solver", "heun", r"`solver` must be one of \['euler', 'midpoint', 'rk4', 'dopri5'\]"),
        ("num_inference_steps", 0, "num_inference_steps must be >= 1"),
        ("num_inference_steps", 3, "num_inference_steps=3 is not a multiple of 2"),
        ("gamma", "large", "`gamma` must be 'auto' or a finite float >= 0"),
        ("gamma", "-2", "`gamma` must be 'auto' or a finite float >= 0"),
        ("gamma_ratio", 0.0, "`gamma_ratio` must be a finite float > 0"),
        ("num_clusters", -1, "`num_clusters` must be an integer >= 0"),
        ("pca_components", 0, "`pca_components` must be an integer >= 1"),
        ("horizon", 10, "`horizon` must be a multiple of 2\\*\\*len\\(down_dims\\)=8"),
        ("n_action_steps", 16, "`n_action_steps` must be <= horizon - n_obs_steps \\+ 1"),
        ("ema_max_decay", 1.0, "`ema_max_decay` must be in \\[ema_min_decay, 1\\)"),
        ("ode_atol", 0.0, "`ode_atol` must be > 0"),
        ("time_scale", -1.0, "`time_scale` must be a finite float > 0"),
    ],
)
def test_bad_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        CotConfig(device="cpu", **{field: value})


def test_midpoint_nfe_must_be_even_but_euler_is_free():
    CotConfig(device="cpu", solver="euler", num_inference_steps=1)
    CotConfig(device="cpu", solver="rk4", num_inference_steps=4)
    CotConfig(device="cpu", solver="dopri5")


def test_gamma_float_is_parsed():
    assert CotConfig(device="cpu", gamma="1e4").gamma_value == 1e4
    assert CotConfig(device="cpu", gamma=2.5).gamma_value == 2.5
    assert CotConfig(device="cpu").gamma_value == "auto"


def test_pca_components_larger_than_feature_size():
    cfg = tiny_config(image_hw=(8, 8), crop_shape=None, pca_components=385)  # 2 x 3 x 8 x 8 = 384
    with pytest.raises(
        ValueError, match="`pca_components`=385 is larger than the flattened image feature size 384"
    ):
        CotPolicy(cfg)


def test_no_image_and_no_state():
    cfg = CotConfig(
        device="cpu",
        input_features={},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
    )
    with pytest.raises(ValueError, match="`coupling`='cot'.*needs at least one input"):
        cfg.validate_features()


def test_crop_larger_than_image():
    cfg = tiny_config(image_hw=(32, 32), crop_shape=(40, 40))
    with pytest.raises(ValueError, match="`crop_shape`"):
        CotPolicy(cfg)


def test_cameras_must_share_a_shape():
    cfg = tiny_config(image_hw=(32, 32))
    cfg.input_features["observation.images.wrist"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 24, 24))
    with pytest.raises(ValueError, match="all cameras must share one shape"):
        cfg.validate_features()
