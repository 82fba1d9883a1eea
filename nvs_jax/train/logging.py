"""Logging of a run: a tqdm bar (step rate, ETA), ``metrics.jsonl``, TensorBoard event files
(tensorboardX) and PNG image grids (input / prediction / target / depth) in ``workdir/images``.

A value that is not finite (a validation metric with no defined value, such as PSNR on an empty mask)
is logged as ``null`` in ``metrics.jsonl`` and left out of TensorBoard; the first time a metric has no
value the run says so once."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Mapping

import jax
import numpy as np

from nvs_jax.io import atomic_write_bytes
from nvs_jax.visual import depth_to_rgb, image_grid, save_png

__all__ = ["Logger", "visual_rows", "image_grid", "save_png"]


def visual_rows(batch: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows of a sample grid: input / prediction / target / depth / gt depth (those that exist)."""
    rows = {}
    if "src_image" in batch:
        rows["input"] = batch["src_image"]
    rows["prediction"] = pred["image"]
    target = batch.get("tgt_image", batch.get("image"))
    if target is not None:
        rows["target"] = target
    if "depth" in pred:
        rows["depth"] = depth_to_rgb(np.asarray(pred["depth"]))
    gt = batch.get("tgt_depth", batch.get("depth"))
    if gt is not None and "depth" in pred:
        rows["gt depth"] = depth_to_rgb(np.asarray(gt))
    return rows


class Logger:
    """metrics.jsonl + TensorBoard + tqdm, on process 0 only."""

    def __init__(self, workdir: Path, start: int, total: int, progress: bool, tensorboard: bool):
        self.active = jax.process_index() == 0
        self.workdir = workdir
        if not self.active:
            return
        from tqdm.auto import tqdm

        from nvs_jax.records_io import read_jsonl
        from nvs_jax.train.checkpoints import WorkdirError

        path = workdir / "metrics.jsonl"
        self.unset: set[str] = set()
        if path.exists():  # drop what a killed run logged after its last checkpoint: it will be redone
            try:
                records, note = read_jsonl(path)
            except ValueError as e:
                raise WorkdirError(str(e)) from None
            if note:
                print(note, file=sys.stderr)
            kept = [r for r in records if isinstance(r.get("step"), int) and r["step"] <= start]
            atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in kept).encode())
        self.jsonl = open(path, "a")
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tb"), purge_step=start if start else None)
        self.bar = tqdm(total=total, initial=start, unit="step", dynamic_ncols=True, disable=not progress,
                        desc="train")

    def scalars(self, step: int, values: Mapping[str, float]):
        if not self.active:
            return
        values = {k: float(v) for k, v in values.items()}
        finite = {k: v for k, v in values.items() if math.isfinite(v)}
        for k in values:
            if k not in finite and k not in self.unset:
                self.unset.add(k)
                print(f"{self.workdir / 'metrics.jsonl'}: {k} has no finite value at step {step} ({values[k]}); "
                      "logged as null (said once per metric)", file=sys.stderr)
        rec = {"step": step, "time": time.time(), **{k: finite.get(k) for k in values}}
        self.jsonl.write(json.dumps(rec, allow_nan=False) + "\n")
        self.jsonl.flush()
        for k, v in finite.items() if self.tb is not None else ():
            self.tb.add_scalar(k, v, step)
        if "loss" in finite:
            self.bar.set_postfix(loss=f"{float(values['loss']):.4g}", refresh=False)

    def images(self, step: int, grid: np.ndarray):
        if not self.active:
            return
        save_png(self.workdir / "images" / f"step_{step:07d}.png", grid)
        if self.tb is not None:
            self.tb.add_image("samples", grid, step, dataformats="HWC")

    def advance(self):
        if self.active:
            self.bar.update(1)

    def close(self):
        if self.active:
            self.bar.close()
            self.jsonl.close()
            if self.tb is not None:
                self.tb.close()
