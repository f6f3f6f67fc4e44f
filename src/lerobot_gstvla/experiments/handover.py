"""Success of a policy when the scripted expert executes the first K steps of each episode.

``python -m lerobot_gstvla.experiments.handover --policy.path=CKPT --env.type=gstvla_fetch --env.task=reach,push,pick_place,pick_color
--expert_steps='[0,1,3]'`` rolls out every task from the same seeds (``--seed`` + i, ``--episodes`` per
task): the expert acts for the first K steps, then the policy runs as ``lerobot-eval`` runs it (the env's
and the checkpoint's processors, ``select_action``'s action queue, which starts empty at the hand-over).
K = 0 is the plain evaluation. A success rate that jumps with K = 1 says that the policy fails at rest,
where the scene alone has to tell it where to go, and not once it is moving (docs/experiments.md, "What
limits control: the first step").

``--hide_velocity=true`` zeroes the end-effector and finger velocities in every observation the policy
gets, as they are at rest: how much of the policy's control comes from the motion it observes. The
table (success with its 95 % Wilson interval, LeRobot's ``success_summary``) is printed and written to
``--out`` as JSON.
"""

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.eval_stats import success_summary
from tqdm import tqdm

import lerobot_policy_gstvla  # noqa: F401  (registers --env.type=gstvla_fetch)
from lerobot_gstvla.envs.configs import GstvlaFetchEnvConfig
from lerobot_gstvla.envs.experts import make_expert
from lerobot_gstvla.envs.fetch import POSITION_STATE_NAMES, STATE_NAMES, GstvlaFetchEnv
from lerobot_gstvla.envs.rollout import PolicyDriver

# ee_vx, ee_vy, ee_vz, gripper_width_vel: the entries of the 8-D state that the positions-only one leaves out
VELOCITY_DIMS = [i for i, name in enumerate(STATE_NAMES) if name not in POSITION_STATE_NAMES]


@dataclass
class HandoverConfig:
    env: EnvConfig = field(default_factory=GstvlaFetchEnvConfig)
    policy: PreTrainedConfig | None = None  # --policy.path=CKPT
    # K: how many steps the expert acts before the policy takes over, one table row each
    expert_steps: list[int] = field(default_factory=lambda: [0, 1, 3])
    episodes: int = 20  # per task and K, on seeds seed .. seed + episodes - 1 (the same for every K)
    seed: int = 100000  # the demo's evaluation seeds
    hide_velocity: bool = False  # zero the state's velocities in what the policy is shown
    out: str | None = None  # JSON of the table

    def __post_init__(self):
        if not isinstance(self.env, GstvlaFetchEnvConfig):
            raise ValueError(
                f"--env.type={self.env.type}: the scripted experts exist for --env.type=gstvla_fetch only"
            )
        policy_path = parser.get_path_arg("policy")
        if policy_path:
            self.policy = PreTrainedConfig.from_pretrained(
                policy_path, cli_overrides=parser.get_cli_overrides("policy") or []
            )
            self.policy.pretrained_path = Path(policy_path)
        if self.policy is None or self.policy.pretrained_path is None:
            raise ValueError("experiments.handover evaluates a trained policy: give --policy.path=CKPT")
        if not self.expert_steps or min(self.expert_steps) < 0:
            raise ValueError(f"--expert_steps={self.expert_steps} must list step counts >= 0")
        if self.hide_velocity and not self.env.state_velocity:
            raise ValueError(
                "--hide_velocity=true zeroes the state's velocities, which --env.state_velocity=false leaves out"
            )

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


def rollout(
    env: GstvlaFetchEnv, driver: PolicyDriver, seed: int, expert_steps: int, hide_velocity: bool
) -> bool:
    """One episode from ``reset(seed)``: the expert's first ``expert_steps`` actions, then the policy's."""
    expert = make_expert(env.task)
    obs, _ = env.reset(seed=seed)
    driver.reset()
    for step in range(env._max_episode_steps):
        action = expert.act(env.sim_state())  # every step, so its phase follows the scene
        if step >= expert_steps:
            if hide_velocity:
                state = obs["agent_pos"].copy()
                state[VELOCITY_DIMS] = 0.0
                obs = {**obs, "agent_pos": state}
            action = driver.act(obs, env.task_description)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated:
            return True
        if truncated:
            return False
    return False


def markdown(table: dict) -> str:
    tasks = list(next(iter(table.values())))
    lines = [
        "| expert steps first | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for k, row in table.items():
        cells = [
            f"{r['pc_success']:.0f}% [{r['pc_success_ci95'][0]:.0f}-{r['pc_success_ci95'][1]:.0f}]"
            for r in row.values()
        ]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@parser.wrap()
def handover(cfg: HandoverConfig) -> dict:
    driver = PolicyDriver(cfg.policy, cfg.env)
    outcomes: dict[int, dict[str, list[bool]]] = {k: {} for k in cfg.expert_steps}
    bar = tqdm(total=len(cfg.env.tasks) * len(cfg.expert_steps) * cfg.episodes, desc="hand-over", unit="ep")
    for task in cfg.env.tasks:
        env = GstvlaFetchEnv(task, **cfg.env.gym_kwargs)
        try:
            for k in cfg.expert_steps:
                runs = []
                for i in range(cfg.episodes):
                    runs.append(rollout(env, driver, cfg.seed + i, k, cfg.hide_velocity))
                    bar.update(1)
                outcomes[k][task] = runs
        finally:
            env.close()
    bar.close()
    table = {
        k: {
            **{t: success_summary(r) for t, r in row.items()},
            "overall": success_summary([s for r in row.values() for s in r]),
        }
        for k, row in outcomes.items()
    }
    print(markdown(table))
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(
            json.dumps({"policy": str(cfg.policy.pretrained_path), "success": table}, indent=2)
        )
        logging.info("wrote %s", cfg.out)
    return table


def main():
    from lerobot.utils.utils import init_logging

    init_logging()
    handover()


if __name__ == "__main__":
    main()
