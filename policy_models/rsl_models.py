"""rsl-rl-lib model classes for the paper's 3-D voxel + proprioception network.

rsl-rl-lib (5.x) picks the actor and critic by ``class_name`` and calls them with TensorDict
observations; its CNN model handles 2-D images only. :class:`VoxelModel` is an rsl-rl model
(an ``MLPModel`` subclass, so PPO's interface — distribution, log-probabilities, KL, hidden
state — is the library's) whose body is :class:`~oralscan.policy_models.network.VoxelProprioNet`,
the same module the exported :class:`~oralscan.policy_models.network.Actor` holds, so weights move
between the two with ``load_state_dict``. :class:`ScalarGaussian` is the paper's action
distribution: one state-independent standard deviation shared by the six dimensions, stored as
a log (``log_std``), like ``Actor.log_std``.

Observation groups: the model takes exactly the groups ``["memory", "proprio"]``
(memory (N, C, 51, 55, 30), proprio (N, 21)); no observation normalisation.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.models import MLPModel
from rsl_rl.modules.distribution import GaussianDistribution
from tensordict import TensorDict
from torch import nn
from torch.distributions import Normal

from oralscan.drivers.config import ConfigError
from oralscan.policy_models.network import ActorCritic, NetworkConfig, VoxelProprioNet

__all__ = ["ScalarGaussian", "VoxelModel", "to_actor_critic"]

OBS_GROUPS = ["memory", "proprio"]


class ScalarGaussian(GaussianDistribution):
    """N(mean, σ²·I) with one learned scalar log σ (initialised to log ``init_std``)."""

    def __init__(self, output_dim: int, init_std: float = 1.0, std_range: tuple[float, float] = (1e-3, 10.0)) -> None:
        nn.Module.__init__(self)
        self.output_dim = output_dim
        self.std_type = "log"
        self.log_std = nn.Parameter(torch.tensor(math.log(init_std)))
        self.std_range = [max(std_range[0], 1e-6), std_range[1]]
        self.log_std_range = [math.log(self.std_range[0]), math.log(self.std_range[1])]
        self._distribution: Normal | None = None
        Normal.set_default_validate_args(False)

    def update(self, mlp_output: torch.Tensor) -> None:
        """Set the distribution for the network output (the mean) (N, output_dim)."""
        log_std = self.log_std.clamp(*self.log_std_range)
        self._distribution = Normal(mlp_output, log_std.exp().expand_as(mlp_output))


class VoxelModel(MLPModel):
    """Actor or critic for rsl-rl-lib (module docstring).

    Args:
        obs, obs_groups, obs_set, output_dim: as rsl-rl passes them.
        network: :class:`NetworkConfig` fields to override (plain dict from the train config);
            ``in_channels`` comes from the observation.
        distribution_cfg: rsl-rl distribution config (actor: ``ScalarGaussian``), None for the critic.
        obs_normalization: must be False (the paper's setting).
    """

    def __init__(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str, output_dim: int,
                 network: dict | None = None, distribution_cfg: dict | None = None,
                 obs_normalization: bool = False) -> None:
        nn.Module.__init__(self)
        groups = list(obs_groups[obs_set])
        if groups != OBS_GROUPS:
            raise ConfigError(f"VoxelModel takes the observation groups {OBS_GROUPS}, got {groups} for {obs_set!r}")
        if obs_normalization:
            raise ConfigError("VoxelModel has no observation normalisation (the paper disables it)")
        self.obs_groups, self.obs_dim = groups, int(obs["proprio"].shape[-1])
        self.obs_normalization = False
        self.obs_normalizer = nn.Identity()
        net_kwargs = dict(network or {})
        net_kwargs["in_channels"] = int(obs["memory"].shape[1])
        net_kwargs["grid_shape"] = tuple(int(s) for s in obs["memory"].shape[2:])
        net_kwargs["proprio_dim"] = self.obs_dim
        net_kwargs["action_dim"] = output_dim
        for key in ("conv_channels", "voxel_mlp", "proprio_mlp", "fusion_mlp"):
            if key in net_kwargs:
                net_kwargs[key] = tuple(net_kwargs[key])
        self.net_cfg = NetworkConfig(**net_kwargs)
        if distribution_cfg is not None:
            from rsl_rl.utils import resolve_class
            dist_class, dist_kwargs = resolve_class(distribution_cfg)
            self.distribution = dist_class(output_dim, **dist_kwargs)
        else:
            self.distribution = None
        self.net = VoxelProprioNet(self.net_cfg, output_dim)

    def forward(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state=None,
                stochastic_output: bool = False) -> torch.Tensor:
        """(N, output_dim): the mean / value, or a sample with ``stochastic_output``."""
        out = self.net(obs["memory"], obs["proprio"])
        if self.distribution is not None:
            if stochastic_output:
                self.distribution.update(out)
                return self.distribution.sample()
            return self.distribution.deterministic_output(out)
        return out

    def get_latent(self, obs: TensorDict, masks=None, hidden_state=None) -> torch.Tensor:
        """Not used: the network consumes the two groups separately."""
        raise NotImplementedError("VoxelModel has no concatenated latent; call forward()")


def to_actor_critic(actor_model: VoxelModel, critic_model: VoxelModel) -> ActorCritic:
    """The paper's :class:`ActorCritic` (export format) holding the rsl-rl models' weights."""
    ac = ActorCritic(actor_model.net_cfg)
    ac.actor.net.load_state_dict(actor_model.net.state_dict())
    ac.critic.net.load_state_dict(critic_model.net.state_dict())
    with torch.no_grad():
        ac.actor.log_std.copy_(actor_model.distribution.log_std.detach())
    return ac

