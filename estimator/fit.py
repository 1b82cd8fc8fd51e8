"""The one training loop of every estimator model (the paper's MLP, the improved estimator).

:func:`fit` runs mini-batch epochs in the order of one seeded torch generator, keeps the weights of the epoch
with the best selection score and restores them at the end; the trainers plug in their loss, optimiser,
learning-rate schedule and selection score. torch is the optional ``train`` extra (imported by the callers).
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable


def fit(net: Any, n: int, batch_loss: Callable[[Any], Any], opt: Any, *, epochs: int, batch_size: int,
        generator: Any, evaluate: Callable[[int, float, float], tuple[float, dict[str, Any], str]],
        step_schedule: Any = None, epoch_schedule: Any = None, patience: int = 0,
        log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train ``net`` for up to ``epochs`` epochs over ``n`` samples in batches of ``batch_size``.

    ``batch_loss(idx)`` returns the loss tensor of the samples ``idx`` (a batch of a fresh permutation drawn from
    ``generator`` each epoch); ``step_schedule`` is stepped after every optimiser step, ``epoch_schedule``
    after every epoch. ``evaluate(epoch, train_loss, lr)`` returns (selection score, the epoch's history
    record, its log line); the lowest score wins. ``patience`` > 0 stops after that many epochs without a
    better score. A non-finite training loss raises (the training diverged). Returns ``history``,
    ``best_epoch``, ``epochs_run``, ``train_seconds``; ``net`` holds the best epoch's weights, in eval mode."""
    import torch

    history: list[dict[str, Any]] = []
    best: tuple[float, int, dict | None] = (math.inf, -1, None)
    t_start = time.perf_counter()
    for epoch in range(1, epochs + 1):
        t0 = time.perf_counter()
        net.train()
        perm = torch.randperm(n, generator=generator)
        total = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            opt.zero_grad(set_to_none=True)
            loss = batch_loss(idx)
            loss.backward()
            opt.step()
            if step_schedule is not None:
                step_schedule.step()
            total += float(loss.detach()) * idx.shape[0]
        train_loss = total / n
        lr_used = float(opt.param_groups[0]["lr"])
        if epoch_schedule is not None:
            epoch_schedule.step()
        score, record, line = evaluate(epoch, train_loss, lr_used)
        seconds = time.perf_counter() - t0
        history.append({"epoch": epoch, **record, "seconds": seconds})
        better = score < best[0]
        if better:
            best = (score, epoch, {k: v.detach().clone() for k, v in net.state_dict().items()})
        log(f"epoch {epoch:3d}/{epochs}  {line}{'  *' if better else ''}  {seconds:.1f} s")
        if not math.isfinite(train_loss):
            raise RuntimeError(f"training diverged at epoch {epoch} (train loss {train_loss}); lower training.lr")
        if patience > 0 and epoch - best[1] >= patience:
            log(f"early stop: no better validation loss for {patience} epochs (best epoch {best[1]})")
            break
    if best[2] is None:
        raise RuntimeError("no epoch gave a finite selection score (empty validation windows?)")
    net.load_state_dict(best[2])
    net.eval()
    return {"history": history, "best_epoch": best[1], "epochs_run": len(history),
            "train_seconds": time.perf_counter() - t_start}
