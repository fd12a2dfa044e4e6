"""A training run's logs, in the forms users open with the usual tools.

- ``OUT/metrics.jsonl``: one JSON object per step (every row of the run, numbers and the stage), appended
  and flushed as each step ends, so it survives a killed run and can be followed with ``tail -f`` or read
  with ``pandas.read_json(path, lines=True)``. A resumed run first cuts it back to the checkpoint's step,
  so each step appears once.
- ``OUT/tensorboard/``: the same numbers as TensorBoard scalars (``stage/key``), when the optional
  ``tensorboard`` package is installed (``pip install .[tensorboard]``); ``tensorboard --logdir OUT``.
- the console: one line every ``log_every`` steps, under a progress bar of the steps;
- Zenoh: the latest logged row on ``deepsimho/<ns>/train/<run>/metrics`` (:class:`MetricsPublisher`),
  which ``trainer status`` shows.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

log = logging.getLogger("trainer.training.logs")

CONSOLE_KEYS = ("loss", "hand", "o2", "rot", "uvd", "deepsim_loss", "deepsim_ae_mm", "deepsim_ae_pred_mm",
                "sim_sd_pred_cm", "mask_fraction", "stability_gated", "stab_grad_norm", "contact_lost")


WAITING = 0.05  # a waited-for-labels fraction over this adds the simulation's shortfall to the console line


def format_row(row: dict) -> str:
    parts = [f"{k}={row[k]:.4g}" for k in CONSOLE_KEYS if k in row]
    line = f"step {row['step']:>6} [{row['stage']}] " + " ".join(parts) + f" waited={row['waited_fraction']:.1%}"
    return line + (f"; {shortfall(row)}" if row["waited_fraction"] > WAITING and "workers_needed" in row else "")


def shortfall(row: dict) -> str:
    """What the simulation lacks, from a row's feed figures (:meth:`trainer.training.algorithm.TrainState.feed`)."""
    need = math.ceil(row["workers_needed"])
    has = row.get("workers")
    more = f", {need - has} more than the {has} there are" if has is not None and need > has else ""
    return (f"labels {row['labels_per_s']:.0f}/s, {row['labels_per_s_unwaited']:.0f}/s without waiting: at "
            f"{1e3 * row['worker_s_per_label']:.1f} ms a label that needs {need} worker cores{more}")


def _jsonable(row: dict) -> dict:
    """Numbers, strings and booleans; NaN and infinities as null (JSON has none)."""
    out = {}
    for k, v in row.items():
        if isinstance(v, float) and not math.isfinite(v):
            out[k] = None
        elif isinstance(v, (bool, int, float, str)):
            out[k] = v
    return out


class MetricsFile:
    """``metrics.jsonl``: append-only, a line per row, flushed per line."""

    def __init__(self, path: Path, keep_before_step: int | None = None):
        self.path = Path(path)
        if keep_before_step is not None and self.path.is_file():
            # A run resumed from a checkpoint at step N redoes the steps from N: drop what it logged after N.
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) < keep_before_step]
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            tmp.replace(self.path)
        elif keep_before_step is None and self.path.exists():
            self.path.unlink()  # a run started afresh
        self._f = open(self.path, "a", encoding="utf-8")

    def write(self, row: dict) -> None:
        self._f.write(json.dumps(_jsonable(row)) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def tensorboard_writer(log_dir: Path, purge_step: int | None):
    """A TensorBoard SummaryWriter, or None when the ``tensorboard`` package is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch's writer needs the tensorboard package
        return None
    return SummaryWriter(str(log_dir), purge_step=purge_step)


class RunLog:
    """Where a run's rows go (see the module docstring); ``__call__(row)`` once per step."""

    def __init__(self, out_dir: Path, start_step: int, total_steps: int, until: int, log_every: int,
                 resumed: bool, say=None, publisher=None, progress: bool | None = None):
        from tqdm import tqdm

        self.log_every, self.until = log_every, until
        self.publisher = publisher
        self.metrics = MetricsFile(Path(out_dir) / "metrics.jsonl", start_step if resumed else None)
        self.tb = tensorboard_writer(Path(out_dir) / "tensorboard", start_step if resumed else None)
        # disable=None: a bar on a terminal, none in a log file (progress=True forces one)
        self.bar = tqdm(total=until, initial=start_step, unit="step", desc="train", leave=False,
                        disable=None if progress is None else not progress, dynamic_ncols=True)
        self.say = say or (lambda m: self.bar.write(m))

    def __call__(self, row: dict) -> None:
        self.metrics.write(row)
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "step" and math.isfinite(v):
                    self.tb.add_scalar(f"{row['stage']}/{k}", v, row["step"])
        if row.get("drained"):
            return
        self.bar.update(1)
        step = row["step"] + 1
        if step % self.log_every == 0 or step == self.until:
            self.say(format_row(row))
            if self.publisher is not None:
                self.publisher(row)

    def close(self) -> None:
        self.bar.close()
        self.metrics.close()
        if self.tb is not None:
            self.tb.close()


class MetricsPublisher:
    """Training metrics over Zenoh: each logged row is put as JSON on ``deepsimho/<ns>/train/<run>/metrics``,
    and the latest row answers queries there (``trainer status`` shows it)."""

    def __init__(self, session, namespace: str, run_id: str):
        import zenoh

        from protocol import Keys

        self.key = Keys(namespace).train_metrics(run_id)
        self.session = session
        self.latest = {"run_id": run_id}
        self._enc = zenoh.Encoding.APPLICATION_JSON
        self._q = session.declare_queryable(self.key, self._answer)

    def _answer(self, query) -> None:
        with query:
            query.reply(self.key, json.dumps(self.latest), encoding=self._enc)

    def __call__(self, row: dict) -> None:
        self.latest = {"run_id": self.latest["run_id"], **{k: v for k, v in row.items()
                                                          if isinstance(v, (int, float, str))}}
        self.session.put(self.key, json.dumps(self.latest), encoding=self._enc)

    def close(self) -> None:
        self._q.undeclare()
