"""What sbrl reads and writes of a TorchRL ``Trainer`` beyond its public API, in one place, and why.

TorchRL 0.14's ``Trainer.state_dict()`` holds the collector's state, the loss module, the counters
(``collected_frames``, ``_optim_count``, ``_last_log``) and every registered module. It is not
enough for a run that resumes to the same numbers, for two reasons:

* it leaves out the log history (``Trainer._log_dict``): the values logged so far, which
  ``curves.png``, the progress description and a resumed run's ``metrics.json`` read;
* it saves the collector's state, which for a plain (untransformed) env is an empty env state that
  the collector's ``load_state_dict`` then refuses strictly; sbrl's collectors are rebuilt from the
  config, their policy weights synced from the trained networks, and their data reseeded per
  iteration, so nothing of theirs needs saving.

So :func:`trainer_state` saves the counters, the log history and the registered modules' state
dicts, and :func:`load_trainer_state` restores them; :func:`log_history` and
:func:`close_progress_bar` are the two other private reads. Nothing else in sbrl touches the
trainer's private attributes.
"""

from __future__ import annotations


def trainer_state(trainer) -> dict:
    """The state of a TorchRL ``Trainer`` a resumed run needs: counters, log history and registered modules."""
    return {
        "collected_frames": int(trainer.collected_frames),
        "optim_count": int(trainer._optim_count),
        "last_log": dict(trainer._last_log),
        "log_history": log_history(trainer),
        "modules": {name: module.state_dict() for name, module in trainer._modules.items()},
    }


def load_trainer_state(trainer, state: dict) -> None:
    """Restore what :func:`trainer_state` saved into a freshly built trainer with the same modules."""
    missing = sorted(set(trainer._modules) - set(state["modules"]))
    if missing:
        raise KeyError(f"the checkpoint has no state for the trainer modules {missing}; it was written by another configuration.")
    trainer.collected_frames = state["collected_frames"]
    trainer._optim_count = state["optim_count"]
    trainer._last_log = dict(state["last_log"])
    trainer._log_dict.clear()
    trainer._log_dict.update({k: list(v) for k, v in state["log_history"].items()})
    for name, module in trainer._modules.items():
        module.load_state_dict(state["modules"][name])


def log_history(trainer) -> dict[str, list[float]]:
    """Every value the trainer has logged so far, by name, as floats (TorchRL keeps them, whatever its ``log_interval``)."""
    return {k: [float(v) for v in vs] for k, vs in trainer._log_dict.items()}


def last_logged(trainer, key: str) -> float | None:
    """The latest value logged under ``key``, ``None`` before the first."""
    history = trainer._log_dict.get(key)
    return float(history[-1]) if history else None


def close_progress_bar(trainer) -> None:
    """Close the trainer's tqdm bar if it opened one (``Trainer.train`` leaves it open when a hook raises)."""
    if getattr(trainer, "_pbar", None) is not None:
        trainer._pbar.close()


def resume_progress_bar(trainer) -> None:
    """Start the trainer's tqdm bar at the frames already collected (a resumed run's), as a ``"setup"`` op.

    ``Trainer.train`` opens its bar at 0 whatever ``collected_frames`` a checkpoint restored.

    Example:
        >>> import io
        >>> from types import SimpleNamespace
        >>> from tqdm import tqdm
        >>> trainer = SimpleNamespace(_pbar=tqdm(total=100, file=io.StringIO()), collected_frames=40)
        >>> resume_progress_bar(trainer); trainer._pbar.n
        40
    """
    bar = getattr(trainer, "_pbar", None)
    if bar is not None and trainer.collected_frames > bar.n:
        bar.update(trainer.collected_frames - bar.n)
