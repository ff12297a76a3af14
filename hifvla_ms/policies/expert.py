"""The scripted experts as a `BatchedPolicy` (reads `privileged/...`, one action per step)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from hifvla_ms.experts import make_expert
from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements


class ExpertPolicy(BatchedPolicy):
    """Closed-loop scripted expert of `task_id` for N envs; `noise_std` > 0 gives diverse demos.

    `memoryless=True` is the expert that sees only what the current frame reveals (policy name
    "expert-memoryless"; see `ScriptedExpert.memoryless_view`).
    """

    requirements = PolicyRequirements(obs="state", chunk=1, privileged=True, info_keys=("elapsed_steps",))

    def __init__(
        self,
        task_id: str,
        num_envs: int,
        noise_std: float = 0.0,
        seed: int = 0,
        device: str | torch.device = "cpu",
        memoryless: bool = False,
    ):
        super().__init__(num_envs=num_envs, action_dim=7)
        self.task_id = task_id
        name = "expert-memoryless" if memoryless else "expert"
        self.policy_id = f"{name}:{task_id}" + (f":noise{noise_std:g}" if noise_std else "")
        self.expert = make_expert(
            task_id, num_envs=num_envs, device=device, noise_std=noise_std, seed=seed, memoryless=memoryless
        )
        self.in_keys = ["privileged", ("info", "elapsed_steps")]

    def reset_envs(self, env_idx: torch.Tensor) -> None:
        self.expert.reset(env_idx.to(self.expert.device))

    def predict_chunk(self, td: TensorDictBase, env_idx: torch.Tensor) -> torch.Tensor:
        if "privileged" not in td:
            raise KeyError(
                f"the expert for {self.task_id} needs privileged/... keys; is this one of our tasks?"
            )
        priv = {k: v for k, v in td.get("privileged").items()}
        # The phase machine advances every env each call, so it is always queried for all N envs
        # (chunk=1: every env needs a new action every step).
        action = self.expert.act(priv)
        return action[env_idx.to(action.device)].unsqueeze(1)
