"""A run's model card: ``model_card.md`` in the run folder, how the policy was trained and what it scored.

``flexarm train`` writes it after the final validation figure: the exact command, the source commit (when the
package runs from a git checkout), the versions, the base controller and the settings that differ from
:class:`agents.features.ResidualConfig`'s defaults, the budget and its time, the robot, and the validation figure
(the final policy and the composite alone on ``VAL_SEEDS[:n_eval_episodes]`` of the robot). Test figures are
never computed here: a model card that ships adds them from ``flexarm compare`` (``docs/residual_rl.md``).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import yaml

from agents.config import ENV_ID, ROBOT_ENVS
from agents.features import ResidualConfig
from agents.files import write_text
from agents.policy import base_name

__all__ = ["MODEL_CARD", "model_card", "source_commit", "write_model_card"]

MODEL_CARD = "model_card.md"
SOURCE_ROOT = Path(__file__).resolve().parents[1]


def source_commit(root: Path = SOURCE_ROOT) -> str | None:
    """The git commit of the source tree the package runs from (None outside a git checkout), with ``-dirty`` when
    tracked files differ from it."""
    if not (root / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True)  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def _changed_settings(env: dict[str, Any]) -> dict[str, Any]:
    defaults = ResidualConfig.defaults()
    return {k: v for k, v in env.items() if k in defaults and v != defaults[k]}


def model_card(out: str | Path, val: dict[str, Any]) -> str:
    """The model card's text of the finished run in ``out``, with ``val`` (:func:`agents.train.val_summary`)."""
    out = Path(out)
    cfg = yaml.safe_load((out / "config.yml").read_text())
    run = json.loads((out / "run.json").read_text())
    env = cfg["env"]
    base = "none (from scratch)" if cfg.get("from_scratch") else base_name(env)
    settings = ", ".join(f"{k} {v}" for k, v in _changed_settings(env).items()) or "none"
    versions = ", ".join(f"{k} {v}" for k, v in run["versions"].items())
    n = len(val["seeds"])
    cut = 1.0 - val["policy"] / val["composite"]
    env_id = cfg.get("env_id", ENV_ID)  # a run of an earlier release: the one-link task
    return "\n".join([
        f"# Model card: {run['algo'].upper()} residual, training seed {run['seed']}", "",
        f"- Command: `{run['command']}`",
        f"- Source commit: {source_commit() or 'unknown (not a git checkout)'}",
        f"- Versions: {versions}",
        f"- Robot: {ROBOT_ENVS[env_id]} (trained on {env_id})",
        f"- Base controller: {base}; plants: {env['scenario']} ({env['level']}), "
        f"{'randomised' if env['randomize'] else 'fixed'}",
        f"- Settings that differ from ResidualConfig's defaults: {settings}",
        f"- Budget: {run['agent_steps']} agent steps ({run['warmup_transitions']} of warm-up), {cfg['n_envs']} "
        f"sub-envs, net {cfg['net_arch']}; {run['total_seconds']:.1f} s of training "
        f"(warm-up {run['warmup_seconds']:.1f} s, learning {run['learn_seconds']:.1f} s)",
        f"- VAL ({n} validation plants, VAL_SEEDS[:{n}]): RMS tracking error after 1 s {val['policy']:.5f} rad, "
        f"the composite alone {val['composite']:.5f} rad: a cut of {100 * cut:.1f} %",
        "- TEST: not measured by the training run (`flexarm compare` on the headline plants gives it)", "",
    ])  # fmt: skip


def write_model_card(out: str | Path, val: dict[str, Any]) -> Path:
    """Write :func:`model_card` to ``out/model_card.md`` (atomically) and return its path."""
    return write_text(Path(out) / MODEL_CARD, model_card(out, val))
