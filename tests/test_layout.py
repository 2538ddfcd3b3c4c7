"""The package's shape: a light plugin import, pure-math core, old checkpoints still load and act."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "lerobot_cot"
OLD = Path(__file__).parent / "data" / "checkpoint_v0_1_flat"
HEAVY = ("mujoco", "gymnasium_robotics", "tslearn", "zarr", "gym_pusht", "scipy", "sklearn", "matplotlib", "dm_control",
         "stable_baselines3")


@pytest.mark.slow
def test_plugin_import_loads_nothing_heavy():
    code = (
        "import sys, lerobot_policy_cot\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "assert PreTrainedConfig.get_choice_class('cot').__name__ == 'CotConfig'\n"
        "assert EnvConfig.get_choice_class('pointmaze').__name__ == 'PointMazeEnvConfig'\n"
        "assert EnvConfig.get_choice_class('cup').__name__ == 'CupEnvConfig'\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
        "import gymnasium as gym\n"
        "print(any(k.startswith('lerobot_cot/') for k in gym.registry))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "", f"the plugin import loaded {out[0]}"
    assert out[1] == "False", "the plugin import registered gym ids"


@pytest.mark.slow
def test_env_config_registers_its_gym_id_when_asked_and_builds_lazily():
    code = (
        "import sys, gymnasium as gym, lerobot_policy_cot\n"
        "from lerobot.envs.factory import make_env_config\n"
        "cup = make_env_config('cup')\n"
        "assert cup.gym_id in gym.registry and 'dm_control' not in sys.modules\n"
        "cfg = make_env_config('pointmaze')\n"
        "assert 'mujoco' not in sys.modules\n"
        "assert cfg.gym_id in gym.registry\n"
        "env = gym.make(cfg.gym_id, **cfg.gym_kwargs)\n"
        "print('mujoco' in sys.modules, env.reset(seed=0)[0]['agent_pos'].shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True (4,)"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_core_imports_nothing_from_lerobot():
    files = sorted((SRC / "core").rglob("*.py"))
    assert {f.stem for f in files} >= {"flow", "coupling", "solvers", "condition_coupler", "io", "shortcut", "meanflow"}
    for f in files:
        bad = {m for m in _imports(f) if m.split(".")[0] == "lerobot" or m.startswith("lerobot_cot.") and not m.startswith("lerobot_cot.core")}  # fmt: skip
        assert not bad, f"{f.name} imports {bad}"


# core <- policy / envs / data <- eval / robots / deploy: a module imports only from its own layer or below
LAYERS = {"core": 0, "policy": 1, "envs": 1, "data": 1, "eval": 2, "robots": 2, "deploy": 2}


def _absolute_imports(path: Path, src: Path) -> set[str]:
    """Every module ``path`` (under the package folder ``src``) imports, function-level imports too,
    relative ones made absolute."""
    package = ["lerobot_cot", *path.relative_to(src).parent.parts]
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join([*base, *([node.module] if node.module else [])])
            names |= {module} if node.module else {f"{module}.{a.name}" for a in node.names}
    return names


def layer_violations(src: Path) -> list[str]:
    """``file imports module`` for each import of a higher layer (or of any layer, from cli.py)."""
    bad = []
    for f in sorted(src.rglob("*.py")):
        parts = f.relative_to(src).parts
        if len(parts) == 1 and f.name != "cli.py":
            continue  # the package's __init__ registers everything; it is the top
        own = LAYERS[parts[0]] if len(parts) > 1 else -1  # cli.py: below every layer
        for module in _absolute_imports(f, src):
            sub = module.split(".")
            if sub[0] == "lerobot_cot" and len(sub) > 1 and sub[1] in LAYERS and LAYERS[sub[1]] > own:
                bad.append(f"{f.relative_to(src)} imports {module}")
    return bad


def test_layers_import_downwards_only(tmp_path):
    assert layer_violations(SRC) == []
    # the check sees a function-level import and a relative one (what policy and envs once had)
    fake = tmp_path / "lerobot_cot"
    for rel, text in {"policy/m.py": "def f():\n    from lerobot_cot.eval.settings import x\n",
                      "envs/pointmaze/d.py": "from ...eval import plots\n", "eval/ok.py": "from ..policy import m\n",
                      "cli.py": "import lerobot_cot.core.io\n"}.items():  # fmt: skip
        (fake / rel).parent.mkdir(parents=True, exist_ok=True)
        (fake / rel).write_text(text)
    assert layer_violations(fake) == [
        "cli.py imports lerobot_cot.core.io",
        "envs/pointmaze/d.py imports lerobot_cot.eval",
        "policy/m.py imports lerobot_cot.eval.settings",
    ]


def test_no_module_imports_another_modules_private_names():
    for f in SRC.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("lerobot_cot"):
                private = [a.name for a in node.names if a.name.startswith("_")]
                assert not private, f"{f.relative_to(SRC)} imports {private} from {node.module}"


def test_a_checkpoint_written_before_the_move_loads_and_acts_the_same():
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_cot.policy.modeling_cot import CotPolicy

    ckpt = OLD / "pretrained_model"
    ref = torch.load(OLD / "reference.pt")
    policy = CotPolicy.from_pretrained(ckpt).eval()
    assert policy.config.coupling == "cot" and policy.coupler.is_fitted
    assert list(policy.config.input_features) == ["observation.state"]
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    with torch.no_grad():
        action = post(policy.select_action(pre(dict(ref["obs"], task="t")), noise=ref["noise"]))
    torch.testing.assert_close(action, ref["first_action"], rtol=1e-5, atol=1e-4)


@pytest.mark.slow
def test_a_checkpoint_written_before_the_move_evaluates_with_lerobot_eval(tmp_path):
    import json

    from helpers import BIN, offline_env, run

    run(
        [str(BIN / "lerobot-eval"), f"--policy.path={OLD / 'pretrained_model'}", "--env.type=pointmaze",
         "--env.episode_length=20", "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={tmp_path / 'e'}"],
        offline_env(tmp_path),
    )  # fmt: skip
    overall = json.loads((tmp_path / "e" / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2 and overall["pc_success"] == 0.0  # 20 steps cannot reach the goal
