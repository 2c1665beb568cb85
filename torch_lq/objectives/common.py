"""The base of the exact (model-based) losses: a policy, the system and optionally the optimum f*."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from torchrl.objectives import LossModule

from torch_lq import exact
from torch_lq.modules import GaussianLinearPolicy
from torch_lq.system import LQSystem

__all__ = ["ModelBasedLoss"]


class ModelBasedLoss(LossModule):
    """Base of the exact (model-based) losses: a policy, the system, and optionally f*.

    The policy's Parameters are registered with ``convert_to_functional`` under
    ``actor_network_params`` (the same Parameter objects, so optimisers built on
    ``policy.parameters()`` or ``loss.parameters()`` act on the policy itself).
    """

    actor_network: GaussianLinearPolicy
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    @dataclass
    class _AcceptedKeys:
        """The model-based losses read no tensordict entries; nothing to configure."""

    default_value_estimator = None
    in_keys: list = []

    def __init__(self, policy: GaussianLinearPolicy, system: LQSystem, *,
                 optimum: float | exact.RiccatiSolution | None = None) -> None:
        if not isinstance(policy, GaussianLinearPolicy):
            raise TypeError(f"policy must be a GaussianLinearPolicy, got {type(policy).__name__}")
        if not isinstance(system, LQSystem):
            raise TypeError(f"system must be an LQSystem, got {type(system).__name__}")
        if (policy.action_dim, policy.state_dim) != (system.action_dim, system.state_dim):
            raise ValueError(f"policy has K of shape [*pop, {policy.action_dim}, {policy.state_dim}], but the system "
                             f"needs [*pop, n, m] = [*pop, {system.action_dim}, {system.state_dim}]")
        if policy.K.dtype != system.dtype:
            raise TypeError(f"policy dtype {policy.K.dtype} differs from the system's {system.dtype}")
        super().__init__()
        self.convert_to_functional(policy, "actor_network")
        self.system = system
        if isinstance(optimum, exact.RiccatiSolution):
            optimum = optimum.cost
        if optimum is not None and not isinstance(optimum, (int, float)):
            raise TypeError(f"optimum must be a float, a RiccatiSolution or None, got {type(optimum).__name__}")
        self.optimal_cost = None if optimum is None else float(optimum)

    def _policy_parameters(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy's (K, L_raw) Parameters."""
        return self.actor_network_params["K"], self.actor_network_params["L_raw"]

    def _add_gap(self, out: TensorDict, f: torch.Tensor) -> TensorDict:
        """Add ``optimality_gap`` = f − f* when f* is known."""
        if self.optimal_cost is not None:
            out.set("optimality_gap", f - self.optimal_cost)
        return out
