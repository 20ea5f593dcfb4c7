"""Translate the task's ``[ppo]`` section into the train_cfg dictionary rsl_rl 5.x expects, and
``train.logger`` into that dictionary's ``logger`` entry."""

from __future__ import annotations

from typing import Any

from lapp_cli.spec.models import PpoSpec, TrainSpec


def rsl_rl_config(ppo: PpoSpec) -> dict[str, Any]:
    """rsl_rl's train_cfg for ``OnPolicyRunner``, of which we use the algorithm and the networks, never
    ``learn()``: so no ``save_interval`` (``train.save_interval`` drives our checkpointer) and no
    ``check_for_nan`` (the loop runs rsl_rl's ``check_nan`` on every env step itself)."""

    def model(hidden: list[int], stochastic: bool) -> dict[str, Any]:
        cfg: dict[str, Any] = {"class_name": "MLPModel", "hidden_dims": list(hidden),
                               "activation": ppo.activation, "obs_normalization": ppo.empirical_normalization}
        if stochastic:
            cfg["distribution_cfg"] = {"class_name": "GaussianDistribution", "init_std": ppo.init_noise_std}
        return cfg

    return {
        "num_steps_per_env": ppo.num_steps_per_env,
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "multi_gpu": None,
        "actor": model(ppo.actor_hidden, stochastic=True),
        "critic": model(ppo.critic_hidden, stochastic=False),
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": ppo.num_learning_epochs,
            "num_mini_batches": ppo.num_mini_batches,
            "clip_param": ppo.clip_param,
            "gamma": ppo.gamma,
            "lam": ppo.lam,
            "value_loss_coef": ppo.value_loss_coef,
            "entropy_coef": ppo.entropy_coef,
            "learning_rate": ppo.learning_rate,
            "max_grad_norm": ppo.max_grad_norm,
            "schedule": ppo.schedule,
            "desired_kl": ppo.desired_kl,
            "use_clipped_value_loss": True,
        },
    }


def logger_config(train: TrainSpec) -> str | dict[str, Any]:
    """rsl_rl's ``train_cfg["logger"]`` for ``train.logger``: the string ``"tensorboard"``, or the dict form
    that names one of rsl_rl's writers and its arguments (the string ``"wandb"`` is deprecated there)."""
    if train.logger == "wandb":
        return {"class_name": "WandbLogWriter", "project_name": train.wandb_project}
    return "tensorboard"
