"""``trainer train`` as a function: build the run, resume it, attach the simulation pool, run
:func:`trainer.training.algorithm.algorithm_1`, checkpoint.

The training loop itself is in :mod:`trainer.training.algorithm`; how a run is built, in :mod:`trainer.training.factory`;
where its rows go, in :mod:`trainer.training.logs`. Here: the checkpoint (``OUT/checkpoint.pt``, written
atomically, with the resolved configuration beside it as ``OUT/config.yaml``) and the order of things.
"""

from __future__ import annotations

import collections
import logging
import os
import re
from pathlib import Path

from .algorithm import Pending, TrainState, algorithm_1
from .checkpoint_io import save_checkpoint_file
from .config import ConfigError, TrainConfig, checkpoint_config, config_diff
from .device import device_name
from .factory import Run, attach_labels, build_run, load_ik_weights, open_pool, read_checkpoint
from .logs import MetricsPublisher, RunLog

log = logging.getLogger("trainer.training.train")

CHECKPOINT = "checkpoint.pt"
CONFIG_FILE = "config.yaml"


def save_checkpoint(run: Run, state: TrainState, path: Path | None = None) -> Path:
    """Everything exact resume needs, in one file written atomically. Batches in flight are waited for
    and saved with their labels."""
    path = path or run.out / CHECKPOINT
    for p in state.pending:
        p.wait(state.clock)
    d = {"step": state.step, "config": run.cfg.to_dict(), "net": run.net.state_dict(),
         "deepsim": run.deepsim.state_dict(), "opt_base": run.opt_base.state_dict(),
         "opt_sim": run.opt_sim.state_dict(), "pending": [p.state_dict() for p in state.pending],
         "history": state.history, "clock": state.clock,
         "replay": None if run.replay is None else run.replay.state_dict(),
         "ae_pred_ema_mm": state.ae_pred_ema_mm, "depth_radius_m": run.net.depth_radius_m,
         "device": str(run.device), "device_name": device_name(run.device)}
    return save_checkpoint_file(d, path)


def load_checkpoint(run: Run, path: Path, say=log.info) -> TrainState:
    """Restore the networks, optimisers and replay buffer of ``run`` from ``path``; its TrainState. A
    checkpoint written with another configuration is resumed with this one, after a warning listing
    the differences; one written on another device resumes on this run's."""
    d = read_checkpoint(path)
    was = checkpoint_config(d)
    diff = config_diff(was, run.cfg)
    if diff:
        say(f"warning: resuming {path} with a different configuration: {'; '.join(diff)}")
    run.net.load_state_dict(d["net"])
    run.opt_base.load_state_dict(d["opt_base"])
    ds = run.cfg.deepsim
    if not was.train.use_deepsim and (ds.init_checkpoint or was.deepsim.variant != ds.variant):
        # The checkpoint's DeepSim never trained (a base stage's, perhaps of another variant): the run keeps
        # the one it was built with (from deepsim.init_checkpoint, or freshly initialised) and its optimiser.
        say(f"DeepSim: {ds.variant} from {ds.init_checkpoint or 'its initialisation'}, not {path}'s untrained "
            f"{was.deepsim.variant}")
    elif was.deepsim.variant != ds.variant:
        raise ConfigError(f"{path} holds a trained {was.deepsim.variant} DeepSim, but deepsim.variant is "
                          f"{ds.variant}: resume it with its own variant or use another out_dir")
    else:
        run.deepsim.load_state_dict(d["deepsim"])
        run.opt_sim.load_state_dict(d["opt_sim"])
    if run.replay is not None and d.get("replay"):
        run.replay.load_state_dict(d["replay"], run.device)
    return TrainState(step=d["step"], pending=collections.deque(Pending.from_state_dict(p, run) for p in d["pending"]),
                      history=d["history"], clock=d["clock"], ae_pred_ema_mm=d.get("ae_pred_ema_mm"))


class TrainResult:
    """What :func:`train` returns: the run's pieces and its final state."""

    def __init__(self, run: Run, state: TrainState, audit: dict | None = None):
        self.run, self.state = run, state
        self.audit = audit  # the pool's audit at the end (SimPool.stats()["audit"]), when it simulated

    @property
    def checkpoint(self) -> Path:
        return self.run.out / CHECKPOINT


def train(cfg: TrainConfig, resume: bool = True, log_fn=None, until: int | None = None, metrics=None,
          pool=None, progress: bool | None = None) -> TrainResult:
    """Run (or resume, from ``out_dir/checkpoint.pt``) the configured training up to step ``until``
    (default: the end). ``pool``: an open SimPool to use (kept open); by default one is opened from
    ``cfg.pool`` for the run when it needs labels. ``metrics``: a callable that receives every logged
    row (default: the Zenoh publisher on the pool's session). ``log_fn``: where console lines go."""
    say = log_fn or log.info
    run = build_run(cfg)
    cfg = run.cfg  # resolved: stages given in epochs are in steps too
    say(f"training on {run.device} ({device_name(run.device)}){', bf16 autocast' if run.amp else ''}"
        + (" (train.amp is for CUDA: off here)" if cfg.train.amp and not run.amp else ""))
    path = run.out / CHECKPOINT
    resumed = resume and path.is_file()
    if resumed:
        try:
            state = load_checkpoint(run, path, say)
        except BaseException:  # e.g. a checkpoint refused by weights_only=True: nothing left running
            run.close()
            raise
        say(f"resumed from {path} at step {state.step}")
    else:
        state = TrainState()
        if not cfg.model.init_checkpoint:  # a base network from elsewhere brings its own IK network
            load_ik_weights(run, say)
    (run.out / CONFIG_FILE).write_text(cfg.to_yaml())
    until = run.total_steps if until is None else min(until, run.total_steps)
    own_pool = pool is None and run.simulates
    publisher = None
    try:
        if own_pool:
            pool = open_pool(cfg.pool)
        if run.simulates:
            run.labels = attach_labels(pool, run.topology, run.table, cfg.pool.label_cache)
        if pool is not None and metrics is None:
            run_id = re.sub(r"[^A-Za-z0-9_.\-]", "-", f"{cfg.name}-{os.getpid()}")
            publisher = metrics = MetricsPublisher(pool.session, cfg.pool.namespace, run_id)
        rows = RunLog(run.out, state.step, run.total_steps, until, cfg.train.log_every, resumed, say=say,
                      publisher=metrics, progress=progress)
        try:
            algorithm_1(run, state, until, rows, checkpoint=lambda: save_checkpoint(run, state))
        finally:
            rows.close()
        save_checkpoint(run, state)  # at the end, or where we were told to stop (resume continues from here)
        if pool is not None:
            from ..labels.repairs import audit_lines

            pool.wait_repairs(None, "before the end of training")
            audit = pool.stats()["audit"]
            for line in audit_lines(audit):
                say(line)
    finally:
        if publisher is not None:
            publisher.close()
        if own_pool and pool is not None:
            pool.close()
        run.close()
    return TrainResult(run, state, audit if pool is not None else None)
