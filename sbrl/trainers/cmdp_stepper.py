"""The on-policy update of the CMDP baselines (PPO-L, FOCOPS) per collected batch, as an ``OptimizationStepper``."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives.value import GAE
from torchrl.trainers import OptimizationStepper

from sbrl._validation import check_fraction, check_positive_float, check_positive_int
from sbrl.objectives.common import total_loss
from sbrl.objectives.focops import FOCOPSLoss
from sbrl.trainers.accounting import PhaseClock
from sbrl.trainers.common import DivergenceGuard, SeedStream, derived_seed, guarded_step

COST_SIGNALS = ("cost", "unsafe_margin")


@dataclass
class Constraint:
    """The CMDP constraint: ``signal`` (``cost``: the 0/1 indicator, ``unsafe_margin``: the signed one)
    kept at most ``limit``, per step (``cumulative=False``, PPO-L's form in the paper) or summed over
    an episode (``cumulative=True``, FOCOPS*'s)."""

    signal: str = "unsafe_margin"
    limit: float = 0.0
    cumulative: bool = False

    def __post_init__(self):
        if self.signal not in COST_SIGNALS:
            raise ValueError(f"constraint signal {self.signal!r} is unknown; choose one of {COST_SIGNALS}.")
        self.limit = float(self.limit)

    def measure(self, batch: TensorDictBase) -> float:
        """The constrained quantity over a batch of whole episodes ``(envs, T)``."""
        signal = batch.get(("next", self.signal)).squeeze(-1)
        return float(signal.sum(-1).mean() if self.cumulative else signal.mean())


@dataclass
class PPOSizes:
    """The on-policy update's sizes: ``epochs`` passes over each batch in minibatches, Adam, KL early stop.

    ``target_kl=None`` switches the early stop off (every epoch runs): the default of ``algo=ppo``
    and ``ppo_lag``; ``algo=focops`` keeps its stop at 0.02.
    """

    epochs: int = 10
    minibatch_size: int = 4096
    lr: float = 3e-4
    max_grad_norm: float = 0.5
    target_kl: float | None = 0.02
    gamma: float = 0.99
    gae_lambda: float = 0.95
    value_scale: float = 1.0

    def __post_init__(self):
        check_positive_int("epochs", self.epochs)
        check_positive_int("minibatch_size", self.minibatch_size)
        for name in ("lr", "max_grad_norm", "value_scale") + (("target_kl",) if self.target_kl is not None else ()):
            check_positive_float(name, getattr(self, name))
        check_fraction("gamma", self.gamma)
        check_fraction("gae_lambda", self.gae_lambda)


class CMDPStepper(OptimizationStepper):
    """One on-policy update of PPO-L or FOCOPS on a collected batch of whole episodes.

    Registered as the ``optimization_stepper`` of a stock TorchRL ``Trainer`` with
    ``optim_steps_per_batch=1``; per batch it (1) computes the reward GAE and, with TorchRL's
    ``GAE`` keys remapped, the cost GAE on the constraint's signal; (2) updates the multiplier from
    the batch's measured constraint value against its limit; (3) stores the old policy (FOCOPS);
    (4) runs ``epochs`` passes of minibatch Adam steps on the loss, stopping early when the mean
    approximate KL to the batch's policy exceeds ``target_kl`` (unless it is ``None``); a minibatch loss
    that is not finite or above 1000 times the run's first (plus 1000) stops the run
    (:class:`~sbrl.trainers.common.DivergenceGuard`). Its ``state_dict`` carries the
    loss (networks and multiplier), the optimiser and the iteration.

    Args:
        loss: a :class:`~sbrl.objectives.PPOLagrangianLoss` or :class:`~sbrl.objectives.FOCOPSLoss`.
        actor, critic, cost_critic: the networks (the loss's).
        constraint (Constraint): signal, limit and form.
        sizes (PPOSizes): the update's sizes.
        seed (int): the run's seed (minibatch order of iteration ``k`` is seeded from ``(seed, k)``).
        clock (PhaseClock, optional): sums the update's wall time; default a clock of its own.
    """

    def __init__(self, loss, actor, critic, cost_critic, constraint: Constraint, sizes: PPOSizes | None = None, seed: int = 0, clock=None):
        self.loss, self.actor, self.constraint = loss, actor, constraint
        self.sizes = sizes if sizes is not None else PPOSizes()
        self.seed = int(seed)
        s = self.sizes
        self.reward_gae = GAE(gamma=s.gamma, lmbda=s.gae_lambda, value_network=critic)
        self.cost_gae = GAE(gamma=s.gamma, lmbda=s.gae_lambda, value_network=cost_critic)
        self.cost_gae.set_keys(reward="constraint_signal", value="cost_value", advantage="cost_advantage", value_target="cost_value_target")
        params = [p for p in loss.parameters() if p.requires_grad and p is not loss.multiplier.lam]
        self.optimizer = torch.optim.Adam(params, lr=s.lr)
        self.iteration = 0
        self.clock = PhaseClock() if clock is None else clock
        # one guard for the run: a minibatch's loss is compared with the run's first, not with its own
        # batch's first minibatch (at minibatch 256 one batch's losses spread over three decades on cartpole)
        self.guard = DivergenceGuard("baseline loss", "lower algo.ppo.lr")

    def step(self, trainer, batch: TensorDictBase) -> TensorDict:
        """One update on the collected ``batch`` (its wall time summed as ``update`` on the clock)."""
        return self.clock.timed("update", self._update, batch)

    def _update(self, batch: TensorDictBase) -> TensorDict:
        s = self.sizes
        generator = torch.Generator().manual_seed(derived_seed(self.seed, self.iteration, SeedStream.MINIBATCH_ORDER))
        batch = batch.clone()
        measured = self.constraint.measure(batch)
        batch.set(("next", "constraint_signal"), batch.get(("next", self.constraint.signal)) / s.value_scale)
        batch.set(("next", "reward"), batch.get(("next", "reward")) / s.value_scale)
        with torch.no_grad():
            self.reward_gae(batch)
            self.cost_gae(batch)
            for key in ("advantage", "cost_advantage"):  # back in the signals' units (the critics' stay scaled)
                batch.set(key, batch.get(key) * s.value_scale)
            if isinstance(self.loss, FOCOPSLoss):
                old = self.actor.module[0](batch.select(*self.actor.module[0].in_keys).copy())
                batch.set("old_loc", old.get("loc"))
                batch.set("old_scale", old.get("scale"))
        lam = self.loss.multiplier.update(measured)
        flat = batch.reshape(-1)
        n = flat.numel()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        kl_key = "kl" if isinstance(self.loss, FOCOPSLoss) else "kl_approx"
        epochs_done, last = 0, None
        for epoch in range(s.epochs):
            order = torch.randperm(n, generator=generator)
            kls = []
            for start in range(0, n, s.minibatch_size):
                mini = flat[order[start:start + s.minibatch_size].to(flat.device)]
                out = self.loss(mini)
                guarded_step(self.optimizer, total_loss(out), self.guard, self.iteration, clip=(params, s.max_grad_norm))
                kls.append(float(out.get(kl_key)) if kl_key in out.keys() else 0.0)
                last = out
            epochs_done = epoch + 1
            if s.target_kl is not None and sum(kls) / len(kls) > s.target_kl:
                break
        self.iteration += 1
        metrics = {f"cmdp/{k}": float(last.get(k).detach()) for k in last.keys()}
        metrics.update({"cmdp/measured_cost": measured, "cmdp/cost_limit": self.constraint.limit,
                        "cmdp/multiplier": lam, "cmdp/epochs": float(epochs_done)})
        return TensorDict({k: torch.tensor(v) for k, v in metrics.items()}, batch_size=[])

    def state_dict(self) -> dict:
        return {"iteration": self.iteration, "loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                "sizes": asdict(self.sizes), "guard_first": self.guard.first}

    def load_state_dict(self, state_dict: dict) -> None:
        self.iteration = int(state_dict["iteration"])
        self.loss.load_state_dict(state_dict["loss"])
        self.optimizer.load_state_dict(state_dict["optimizer"])
        self.guard.first = state_dict.get("guard_first")
