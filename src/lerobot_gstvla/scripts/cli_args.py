"""Arguments shared by the plugin's commands: ``--policy.path=<checkpoint>`` of those that read a trained
policy (``gstvla-visualize``, ``gstvla-analyze``; the saved config is loaded with the CLI's ``--policy.*``
overrides, as ``lerobot-eval`` does) and ``--dataset.repo_id`` / ``--dataset.root`` of a local input
dataset (``gstvla-annotate``, ``gstvla-analyze``)."""

from dataclasses import dataclass
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig

import lerobot_policy_gstvla  # noqa: F401  (registers "gstvla", the type --policy.path loads)


@dataclass
class CheckpointArg:
    policy: PreTrainedConfig | None = None  # --policy.path=<ckpt>/pretrained_model

    def __post_init__(self):
        path = parser.get_path_arg("policy")
        if path:
            overrides = parser.get_cli_overrides("policy") or []
            self.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
            self.policy.pretrained_path = Path(path)

    def require_checkpoint(self) -> None:
        if self.policy is None or getattr(self.policy, "pretrained_path", None) is None:
            raise ValueError(
                "give a checkpoint: --policy.path=<output_dir>/checkpoints/last/pretrained_model"
            )

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


@dataclass
class LocalDatasetArg:
    repo_id: str = "local/gstvla_fetch"  # the dataset's id (with root: any local id)
    root: str | None = None  # its directory; None = $HF_LEROBOT_HOME/<repo_id>
