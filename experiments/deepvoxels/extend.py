"""Continue a finished DeepVoxels run of run.py to more steps (in a copy of its work dir) and score it.

    nice -n 10 python experiments/deepvoxels/extend.py WORKDIR STEPS DATA
"""
import json
import sys
import time
from pathlib import Path

from nvs_jax import models, train
from nvs_jax.data import load_dataset

workdir, steps, data = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
spec = models.get("deepvoxels")
over = {"steps": steps, "progress": "false", "tensorboard": "false", "num_devices": "1"}
tc, mc = train.resolve_config(spec, "cpu", over)
tr, va, te = (load_dataset(data, s, image_size=64) for s in ("train", "val", "test"))
t = time.time()
train.fit(spec, tr, workdir, tc, mc, val_ds=va, preset="cpu")
res = {"steps": tc.steps, "train_seconds_added": time.time() - t}
res.update(train.score_run(workdir, te, "test").evaluation.summary)
(workdir.parent / f"{workdir.name}.json").write_text(json.dumps(res, indent=2))
print(res, flush=True)
