"""The shared trainer: every model trains, is scored and is loaded back through this package, so a
difference in a results table is a difference between models.

A model supplies a `nvs_jax.model_interface.ModelSpec` (its batches, its state, its step, its
``predict`` and its evaluator), found by name in the registry (`nvs_jax.models`); the trainer owns the
loop, the keys, sharding, the non-finite guard, checkpoints, logging and resumption. The state pytree,
`apply_gradients` and the shared schedules belong to the model interface and are re-exported here. One
module per concern:

* `config` — `TrainConfig`, ``key=value`` overrides, ``config.json``;
* `state` — a fresh `TrainState`, the run's keys;
* `sharding` — the data-parallel mesh and batch placement (multi-host too);
* `checkpoints` — the work dir, the last and the best checkpoints;
* `logging` — progress bar, ``metrics.jsonl``, TensorBoard, image grids;
* `loop` — the jitted step, `fit`, evaluation over a split, `load_run` / `restore_state` / `score_run`.

``docs/architecture.md`` describes the model interface and how to add a model.
"""

from nvs_jax.data.dataset import batch_indices, get_batch  # noqa: F401  (re-exported for callers)
from nvs_jax.train.checkpoints import (  # noqa: F401
    BATCH_SPEC_FILE, CONFIG_FILE, DATA_FILE, Checkpoints, CorruptCheckpointError, WorkdirError, check_workdir, example_batch, prepare_workdir,
    read_workdir_config, scene_of, write_batch_spec, write_data_record)
from nvs_jax.train.config import (  # noqa: F401
    RESUMABLE_KEYS, SCHEDULES, ConfigError, TrainConfig, apply_overrides, config_from_dict, config_keys,
    config_to_dict, parse_overrides, resolve_config, schedule)
from nvs_jax.train.logging import Logger, image_grid, save_png, visual_rows  # noqa: F401
from nvs_jax.train.loop import (  # noqa: F401
    GUARD_LAG, DataFamilyError, Evaluation, FitResult, NonFiniteError, Scored, best_metric, check_data, check_finite_config,
    check_scene, check_unlocked, compiled_memory, lock_workdir,
    eval_batch, eval_batch_size, evaluate_dataset, fit, load_run, make_eval_step, make_init, make_predict,
    make_train_step, model_optimizers, init_state, step_function, padded_batches, predict_dataset, restore_state, score_run, strip_inputs, train_batch)
from nvs_jax.train.sharding import (  # noqa: F401
    check_batch_size, make_mesh, maybe_initialize_distributed, put_batch, shardings)
from nvs_jax.train.state import (  # noqa: F401
    DTYPE_PROMOTION, KEY_IMPL, TrainState, apply_gradients, create_state, dtype_policy, root_keys, step_key)

__all__ = [
    "TrainConfig", "TrainState", "ConfigError", "WorkdirError", "CorruptCheckpointError", "check_finite_config",
    "check_scene", "check_unlocked", "lock_workdir", "scene_of", "DataFamilyError", "NonFiniteError",
    "create_state", "apply_gradients", "resolve_config", "apply_overrides", "parse_overrides", "config_to_dict",
    "config_from_dict", "config_keys", "schedule", "SCHEDULES", "check_data", "make_mesh", "put_batch",
    "make_train_step", "make_eval_step", "make_predict", "make_init", "Checkpoints", "fit", "FitResult", "load_run",
    "restore_state", "score_run", "predict_dataset", "compiled_memory", "Scored", "evaluate_dataset", "Evaluation", "image_grid", "save_png",
    "visual_rows", "maybe_initialize_distributed", "dtype_policy", "root_keys", "step_key", "strip_inputs",
    "train_batch", "eval_batch", "init_state", "step_function", "padded_batches", "model_optimizers", "best_metric", "KEY_IMPL",
]
