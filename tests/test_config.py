"""Config validation: every bad value is a clear error that names the field."""

import dataclasses

import pytest
from lerobot.configs import FeatureType, PolicyFeature

from helpers import BAD_VALUES, tiny_config
from lerobot_cot.policy.configuration_cot import FIELD_RANGES, CotConfig
from lerobot_cot.policy.modeling_cot import CotPolicy


@pytest.mark.parametrize("field,value", BAD_VALUES)
def test_bad_values_name_the_field_and_its_range(field, value):
    with pytest.raises(ValueError) as err:
        CotConfig(device="cpu", **{field: value})
    msg = str(err.value)
    assert msg.startswith(f"`{field}` must be {FIELD_RANGES[field]}; got "), msg


def test_every_range_is_a_field_and_is_tested():
    names = {f.name for f in dataclasses.fields(CotConfig)}
    assert set(FIELD_RANGES) <= names
    untested = set(FIELD_RANGES) - {f for f, _ in BAD_VALUES} - {"use_group_norm"}  # see below
    assert not untested, f"add a bad value for {sorted(untested)}"


def test_nfe_must_suit_the_solver():
    with pytest.raises(ValueError, match="num_inference_steps=3 is not a multiple of 2"):
        CotConfig(device="cpu", solver="midpoint", num_inference_steps=3)
    with pytest.raises(ValueError, match="num_inference_steps=2 is not a multiple of 4"):
        CotConfig(device="cpu", solver="rk4", num_inference_steps=2)
    with pytest.raises(ValueError, match="`use_group_norm` must be False when pretrained_backbone_weights"):
        CotConfig(device="cpu", pretrained_backbone_weights="ResNet18_Weights.IMAGENET1K_V1")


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


@pytest.mark.slow  # builds and runs policies for seconds each
def test_configs_folder_parses_with_lerobots_train_parser():
    """Every configs/*.json loads as LeRobot's TrainPipelineConfig; the image config is the paper's,
    and the four CPU configs differ only in the method."""
    import json
    from pathlib import Path

    import lerobot.policies.diffusion.configuration_diffusion  # noqa: F401  (registers "diffusion")
    from lerobot.configs.train import TrainPipelineConfig

    root = Path(__file__).resolve().parents[1] / "configs"
    cfgs = {p.stem: TrainPipelineConfig.from_pretrained(p) for p in sorted(root.glob("*.json"))}
    assert set(cfgs) >= {"pusht_image_cot", *(f"pusht_keypoints_{m}" for m in ("cot", "independent", "ot", "diffusion"))}
    g = cfgs["pusht_image_cot"]
    assert (g.policy.type, g.policy.coupling, g.policy.down_dims, g.batch_size) == ("cot", "cot", (512, 1024, 2048), 64)
    assert (g.policy.optimizer_lr, g.policy.optimizer_weight_decay, g.policy.scheduler_warmup_steps) == (1e-4, 1e-6, 1500)
    assert (g.policy.num_clusters, g.policy.pca_components, g.policy.solver, g.policy.num_inference_steps) == (
        64, 100, "midpoint", 2,
    )
    assert g.policy.use_ema and "observation.image" in g.policy.input_features
    raw = {m: json.loads((root / f"pusht_keypoints_{m}.json").read_text()) for m in ("cot", "independent", "ot", "diffusion")}
    for m, c in raw.items():
        assert cfgs[f"pusht_keypoints_{m}"].policy.down_dims == (64, 128, 256)
        assert sorted(c["policy"]["input_features"]) == ["observation.environment_state", "observation.state"]
        assert {k: v for k, v in c.items() if k not in ("policy", "job_name")} == {
            k: v for k, v in raw["cot"].items() if k not in ("policy", "job_name")
        }
    assert [raw[m]["policy"].get("coupling") for m in ("cot", "independent", "ot")] == ["cot", "independent", "ot"]
    m = cfgs["maze2d_cot"]  # the paper's maze settings on a CPU-sized U-Net
    assert (m.env.type, m.env.maze, m.batch_size, m.policy.coupling, m.policy.num_clusters) == ("maze2d", "medium", 64, "cot", 16)
    assert (m.policy.n_obs_steps, m.policy.horizon, m.policy.n_action_steps) == (2, 60, 50)
    assert (m.policy.optimizer_lr, m.policy.scheduler_warmup_steps) == (1e-4, 1500)
