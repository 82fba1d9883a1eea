"""The official PyTorch DeepVoxels train step against ours, on the same CPU, in one process, at our cpu preset.

    nice -n 10 python experiments/bench_deepvoxels/official.py --official /tmp/dv_official [--repeats 5] [--threads 2]

``--official`` is an export of vsitzmann/deepvoxels with its ``pytorch_prototyping`` submodule checked out
in place (``DIR/pytorch_prototyping/pytorch_prototyping.py``); nothing of it is copied here, it is imported
from there. Needs torch (CPU build) in the venv; torchvision and cv2, which the official modules import but
the model and its train step never call, are stubbed when absent.

The official model is built with its own constructors at our ``cpu`` preset's sizes (64² images, 16²
features, R = 16, C = 16, D = 2R = 32, nf0 = 8; the script prints and records the mapping and what the
official code hard-codes differently). Both steps see the same batches of the same synthetic ``object``
scene (our cameras and intrinsics, OpenCV axes, which the official projection shares). One official step
is what one iteration of its training loop computes: lifting and projection indices, forward of G,
D on fake / real / fake-for-G for both targets, backward and Adam for D and G (TensorBoard logging left
out). Ours is ``train.step_function``, jitted and compiled once before timing, as bench.py.

After a warm-up step of each, the steps alternate (official, ours) ``--repeats`` times; the medians and
their ratio (official / ours) are written to official.json next to this file. Both run with
``--threads`` cores: the process is pinned to that many CPUs (for XLA's pool) and torch gets
``set_num_threads``. Expected: a few minutes, most of it our compile (a persistent XLA cache under /tmp
makes a rerun faster).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import math
import os
import re
import sys
import time
import types
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

# The official projection.py computes voxel and frustum coordinates from linear indices with `/`, which
# was integer division on the PyTorch of 2019 and is true division now: every index lands on a wrong,
# fractional coordinate (x ≈ y ≈ 0), which changes which samples are valid and so the amount of work.
# These are its six such divisions, turned into floor divisions in the source text before it is executed
# (in memory only; the file is not touched).
_INT_DIVISIONS = (
    (r"coords\[2\] = lin_ind_volume / \(", "coords[2] = lin_ind_volume // ("),
    (r"coords\[1\] = tmp / self\.grid_dims\[0\]", "coords[1] = tmp // self.grid_dims[0]"),
    (r"coords\[2\] = lin_ind_frustrum / \(", "coords[2] = lin_ind_frustrum // ("),
    (r"coords\[1\] = tmp / self\.projection_image_dims\[0\]", "coords[1] = tmp // self.projection_image_dims[0]"),
)
_EXPECTED_DIVISIONS = 6


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--official", type=Path, required=True,
                    help="export of vsitzmann/deepvoxels with pytorch_prototyping/ checked out inside")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", type=Path, default=Path("/tmp/dv_object64"))
    ap.add_argument("--widths", choices=("cpu", "official"), default="cpu",
                    help="ours at the cpu preset's widths, or at the official code's hard-coded ones (2D width cap "
                         "8 · nf0, occlusion U-Net depth min(log2 D, log2 s)): the same widths in both")
    ap.add_argument("--blocks", choices=("official", "compact"), default="official",
                    help="our nets' blocks (`DeepVoxelsConfig.blocks`): the cpu preset's official blocks, or the "
                         "compact one-conv nets of the earlier runs")
    ap.add_argument("--out", type=Path, default=None,
                    help="default next to this file: official_blocks.json (official_equal_size.json with --widths "
                         "official); with --blocks compact official.json (official_equal_widths.json)")
    args = ap.parse_args(argv)
    if not (args.official / "deep_voxels.py").exists():
        ap.error(f"--official {args.official}: no deep_voxels.py there (an export of vsitzmann/deepvoxels?)")
    if not (args.official / "pytorch_prototyping" / "pytorch_prototyping.py").exists():
        ap.error(f"--official {args.official}: pytorch_prototyping/pytorch_prototyping.py is missing; "
                 "check out the submodule (vsitzmann/pytorch_prototyping) into that folder")
    if args.repeats < 1 or args.threads < 1:
        ap.error("--repeats and --threads must be >= 1")
    if args.out is None:
        names = {("cpu", "compact"): "official.json", ("official", "compact"): "official_equal_widths.json",
                 ("cpu", "official"): "official_blocks.json", ("official", "official"): "official_equal_size.json"}
        args.out = HERE / names[args.widths, args.blocks]
    return args


def official_widths(mc) -> dict:
    """Our config's overrides that give the official code's hard-coded widths at ``mc``'s sizes: the 2D nets'
    cap ``max_channels = 8 · nf0`` (FeatureExtractor, RenderingNet) and the occlusion U-Net's
    ``num_down = min(log2 D, log2 s)`` levels (D = 2R planes, s the frustum side); with the official blocks
    also the occlusion U-Net's doubling widths (``occlusion_widths``), so that the two nets are the same size."""
    return {"max_features": 8 * mc.nf0,
            "occlusion_levels": min(int(math.log2(2 * mc.grid_resolution)), int(math.log2(mc.feature_size)))} | (
        {"occlusion_widths": "official"} if mc.blocks == "official" else {})


# --------------------------------------------------------------------------------------------------
# The official code, imported from the user's directory, made to run on CPU


def import_official(root: Path) -> tuple[dict, list[str]]:
    """The official modules ``{"deep_voxels", "projection", "losses"}`` and the notes on what was
    stubbed or patched to import and run them on this CPU-only machine."""
    import torch

    notes = []
    for name, subs in (("torchvision", ("utils", "models")), ("cv2", ())):
        if importlib.util.find_spec(name) is None:
            mod = types.ModuleType(name)
            for s in subs:
                setattr(mod, s, types.ModuleType(f"{name}.{s}"))
                sys.modules[f"{name}.{s}"] = getattr(mod, s)
            sys.modules[name] = mod
            notes.append(f"{name} not installed: stubbed by an empty module (imported by the official files, "
                         "never called by the model, its losses or the train step)")
    # The official code moves every tensor with .cuda(); on this machine they stay on the CPU.
    torch.Tensor.cuda = lambda self, *a, **k: self
    torch.nn.Module.cuda = lambda self, *a, **k: self
    notes.append("torch.Tensor.cuda and torch.nn.Module.cuda patched to return self (CPU only)")
    os.environ.setdefault("MPLBACKEND", "Agg")
    # The official GRU applies Dropout2d to 5-D volumes: current PyTorch still drops whole channels, as
    # intended, but warns at every call.
    warnings.filterwarnings("ignore", message="dropout2d: Received a 5-D input")

    sys.path.insert(0, str(root))
    path = root / "projection.py"
    src, total = path.read_text(), 0
    for pattern, repl in _INT_DIVISIONS:
        src, n = re.subn(pattern, repl, src)
        total += n
    if total != _EXPECTED_DIVISIONS:
        raise RuntimeError(f"{path}: expected {_EXPECTED_DIVISIONS} index divisions to patch, found {total}; "
                           "is this the official vsitzmann/deepvoxels projection.py?")
    projection = types.ModuleType("projection")
    projection.__file__ = str(path)
    exec(compile(src, str(path), "exec"), projection.__dict__)
    sys.modules["projection"] = projection
    notes.append(f"projection.py: the {total} `lin_ind / n` and `tmp / n` index divisions (true division on "
                 "current PyTorch, which mis-indexes every voxel and frustum sample) executed as floor "
                 "divisions `//`, in memory only")
    import deep_voxels
    import losses
    return {"deep_voxels": deep_voxels, "projection": projection, "losses": losses}, notes


def official_config(mc, ds):
    """Arguments of the official constructors at our model config ``mc`` and the cameras of ``ds``, and the
    mapping as a dict for the JSON."""
    from nvs_jax import camera
    from nvs_jax.deepvoxels import border_pixels

    s = mc.feature_size
    k = camera.scale_intrinsics(ds.intrinsics[0], s / mc.image_size)
    k4 = np.eye(4)
    k4[:3, :3] = k
    # Our planes start where the grid's circumscribed sphere begins (`deepvoxels.plane_depths`); the official
    # near plane is one number per scene (intrinsics.txt). Every camera here is at the same distance.
    dist = np.linalg.norm(ds.c2w[:, :3, 3] - np.asarray(mc.grid_center), axis=-1)
    near = max(float(dist[0]) - 0.5 * math.sqrt(3.0) * mc.grid_side, mc.grid_side / mc.grid_resolution)
    voxel = mc.grid_side / mc.grid_resolution  # official: (1 / grid_dim) * scale
    dv = dict(img_sidelength=mc.image_size, lifting_img_dims=[s, s], frustrum_img_dims=[s, s],
              grid_dims=3 * [mc.grid_resolution], num_grid_feats=mc.grid_features, nf0=mc.nf0,
              use_occlusion_net=mc.use_occlusion)
    proj = dict(lifting_intrinsic=k4, projection_intrinsic=k4, projection_image_dims=[s, s],
                lifting_image_dims=[s, s], depth_min=0.0, depth_max=mc.grid_resolution * voxel + near,
                grid_dims=3 * [mc.grid_resolution], voxel_size=voxel, near_plane=near,
                frustrum_depth=2 * mc.grid_resolution, device="cpu")
    disc = dict(input_nc=3, ndf=mc.disc_features, n_layers=mc.disc_layers)
    n_down_feat = int(math.log2(s))
    mapping = {
        "DeepVoxels(...)": dict(dv),
        "ProjectionHelper(...)": {k_: (v.tolist() if isinstance(v, np.ndarray) else v) for k_, v in proj.items()},
        "PatchDiscriminator(...)": disc,
        "Adam lr (G, D)": [mc.lr_g, mc.lr_d],
        "l1_weight": mc.l1_weight,
        "grid2world": f"identity translated to grid_center {list(mc.grid_center)}",
        "matches": [
            f"image {mc.image_size}², lifting and frustum maps {s}² (official run script hard-codes 64², "
            "the constructors take any size)",
            f"grid {mc.grid_resolution}³ x {mc.grid_features} features, frustum depth 2R = {2 * mc.grid_resolution} "
            f"planes one voxel ({voxel:.4f}) apart from the near plane {near:.4f}",
            f"nf0 {mc.nf0}; occlusion net width 4 (official hard-codes occnet_nf = 4, ours occlusion_features "
            f"{mc.occlusion_features})",
            f"discriminator ndf {mc.disc_features}, {mc.disc_layers} layers (official run script uses the "
            "default ndf 28; the constructor takes ndf)",
            "two target views per step, batch 1, L1 weight 200 + GAN weight 1, Adam 4e-4 for G and D",
        ],
        "mismatches": [
            f"2D net width cap: official max_channels = 8 * nf0 = {8 * mc.nf0} (hard-coded in FeatureExtractor "
            f"and RenderingNet), ours max_features = {mc.max_features}",
            f"occlusion 3D U-Net depth: official num_down = min(log2 D, log2 s) = "
            f"{min(int(math.log2(2 * mc.grid_resolution)), n_down_feat)} (hard-coded), ours occlusion_levels = "
            f"{mc.occlusion_levels}",
            f"loss border: official crops 5 px (hard-coded, from 512²), ours {border_pixels(mc.image_size)} px",
            ("layer layout: ours has the official U-Nets' in-layers, prep and post convs and out-layers "
             "(blocks 'official') but upsamples 2D maps by bilinear x2 + 3x3 conv, not transposed convs"
             if mc.blocks == "official" else
             "layer layout: the official U-Nets add a 3x3 in-layer and out-layer around the stride-2 levels and "
             "upsample 2D maps by transposed convs; ours start at the first stride-2 4x4 conv and upsample by "
             "bilinear x2 + 3x3 conv")
            + "; the official PatchGAN's last level has stride 1 and a sigmoid + log loss",
            "official D runs three times per target (fake detached, real, fake for G); ours runs D on "
            "[real, fake] once for D's loss and on fake once for G's",
            "official lifting/projection indices are computed eagerly each step (boolean masks, variable "
            "sizes); ours are fixed-shape and inside the jitted step",
        ],
    }
    return dv, proj, disc, mapping


class OfficialStep:
    """One iteration of the official training loop on a batch, as its ``train()`` computes it."""

    def __init__(self, mods, dv_kw, proj_kw, disc_kw, mc, *, seed: int = 0):
        import torch

        torch.manual_seed(seed)
        with contextlib.redirect_stdout(io.StringIO()):  # the constructors print every network
            self.model = mods["deep_voxels"].DeepVoxels(**dv_kw)
            self.projection = mods["projection"].ProjectionHelper(**proj_kw)
        self.disc = mods["losses"].PatchDiscriminator(**disc_kw)
        self.gan = mods["losses"].GANLoss()
        self.l1 = torch.nn.L1Loss(reduction="mean")
        self.opt_d = torch.optim.Adam(self.disc.parameters(), lr=mc.lr_d)
        self.opt_g = torch.optim.Adam(self.model.parameters(), lr=mc.lr_g)
        self.grid2world = torch.eye(4)
        self.grid2world[:3, 3] = torch.tensor(mc.grid_center)
        self.l1_weight = mc.l1_weight
        self.writer = types.SimpleNamespace(add_figure=lambda *a, **k: None)
        self.model.train()
        self.disc.train()
        # The official loop calls loss_d.backward(), opt_d.step(), then loss_g.backward(); G's loss runs
        # through D, whose weights opt_d.step() has just changed in place. Tried once on the first step;
        # where current PyTorch refuses it, G's backward runs before D's update (see `step`).
        self.official_order = True
        self.order_error = None

    def batch(self, b):
        """Our host batch -> the official inputs: images [1, 3, H, W] in [-0.5, 0.5], poses [4, 4]."""
        import torch

        img = lambda x: torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))) - 0.5  # noqa: E731
        pose = lambda x: torch.from_numpy(np.asarray(x[0], np.float32))  # noqa: E731
        return {"src": img(b["src_image"]), "src_c2w": pose(b["src_c2w"]),
                "tgt": [img(b["tgt_image"]), img(b["tgt2_image"])], "tgt_c2w": [pose(b["tgt_c2w"]),
                                                                                pose(b["tgt2_c2w"])]}

    def __call__(self, ob) -> dict:
        """One step on official inputs ``ob``: ``{"loss_g", "loss_d", "geometry_s", "valid_lift",
        "valid_proj"}``."""
        import torch

        t0 = time.perf_counter()
        lift = self.projection.comp_lifting_idcs(camera_to_world=ob["src_c2w"], grid2world=self.grid2world)
        proj = [self.projection.compute_proj_idcs(p, grid2world=self.grid2world) for p in ob["tgt_c2w"]]
        if lift is None or None in proj:
            raise RuntimeError("official lifting or projection found no valid voxel for this camera")
        geometry_s = time.perf_counter() - t0
        lift_idcs, lift_coords = lift
        proj_idcs, proj_coords = zip(*proj)
        self.model.integration_net.counter = 1  # skip its TensorBoard gate figures (every 100th call)
        outputs, _ = self.model(ob["src"], proj_idcs, proj_coords, lift_idcs, lift_coords, writer=self.writer)
        outputs = [o[:, :, 5:-5, 5:-5] for o in outputs]
        targets = [t[:, :, 5:-5, 5:-5] for t in ob["tgt"]]
        # The loop's .to(device) copied each cropped target to the GPU contiguously; here it stays on the CPU.
        l1 = [self.l1(o.contiguous().view(-1), t.contiguous().view(-1)) for o, t in zip(outputs, targets)]
        self.opt_d.zero_grad()
        self.opt_g.zero_grad()
        losses_d, losses_g = [], []
        for o, t, l in zip(outputs, targets, l1):
            loss_d_fake = self.gan(self.disc(o.detach()), False)
            loss_d_real = self.gan(self.disc(t), True)
            losses_d.append((loss_d_fake + loss_d_real) * 0.5)
            losses_g.append(self.gan(self.disc(o), True) + l * self.l1_weight)
        loss_d = torch.stack(losses_d).mean()
        loss_g = torch.stack(losses_g).mean()
        loss_d.backward()
        if self.official_order:
            self.opt_d.step()
            try:
                loss_g.backward()
            except RuntimeError as e:
                self.official_order, self.order_error = False, str(e).splitlines()[0]
                return self(ob)
            self.opt_g.step()
        else:
            loss_g.backward(inputs=list(self.model.parameters()))  # D's weights keep loss_d's gradient
            self.opt_d.step()
            self.opt_g.step()
        return {"loss_g": loss_g.item(), "loss_d": loss_d.item(), "geometry_s": geometry_s,
                "valid_lift": int(lift_idcs.numel()), "valid_proj": [int(i.numel()) for i in proj_idcs]}


# --------------------------------------------------------------------------------------------------


def main(argv=None):
    args = parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0))
    if args.threads < len(cpus):
        os.sched_setaffinity(0, cpus[:args.threads])  # before XLA starts its thread pool
    import torch

    torch.set_num_threads(args.threads)

    import jax

    jax.config.update("jax_compilation_cache_dir", "/tmp/jax_cache_bench_dv_official")

    from nvs_jax import models, train
    from nvs_jax.results import machine_info
    from nvs_jax.data import generate, load_dataset

    load_start = os.getloadavg()
    mods, notes = import_official(args.official)
    spec = models.get("deepvoxels")
    over = {"num_devices": "1", "blocks": args.blocks, "gru_candidate": "relu"}  # the official candidate
    tc, mc = train.resolve_config(spec, "cpu", over)
    if args.widths == "official":
        tc, mc = train.resolve_config(spec, "cpu", over | {k: str(v) for k, v in official_widths(mc).items()})
    if not (args.data / "meta.json").exists():
        generate("object", args.data, size=64, views=48, seed=0, progress=False)
    ds = load_dataset(args.data, "train", image_size=tc.image_size)
    dv_kw, proj_kw, disc_kw, mapping = official_config(mc, ds)
    print(json.dumps(mapping, indent=2))

    official = OfficialStep(mods, dv_kw, proj_kw, disc_kw, mc)
    n_official = {"g": sum(p.numel() for p in official.model.parameters()),
                  "d": sum(p.numel() for p in official.disc.parameters())}

    batches = [train.train_batch(spec, mc, ds, tc, i) for i in range(args.repeats + 1)]
    state = train.init_state(spec, mc, batches[0], jax.random.key(0, impl="rbg"))
    n_ours = {k: sum(x.size for x in jax.tree.leaves(v)) for k, v in state.params.items()}
    key = jax.random.key(1, impl="rbg")
    t = time.perf_counter()
    compiled = jax.jit(train.step_function(spec, mc)).lower(state, batches[0], key).compile()
    compile_s = time.perf_counter() - t
    print(f"ours compiled in {compile_s:.1f} s", flush=True)

    ts_official, ts_ours, geometry, info = [], [], [], []
    for i, b in enumerate(batches):  # step 0 of each is the warm-up
        ob = official.batch(b)
        t = time.perf_counter()
        out = official(ob)
        ts_official.append(time.perf_counter() - t)
        geometry.append(out["geometry_s"])
        info.append(out)
        t = time.perf_counter()
        state, m = compiled(state, b, key)
        jax.block_until_ready(state)
        ts_ours.append(time.perf_counter() - t)
        print(f"step {i}: official {ts_official[-1]:.3f} s (loss_g {out['loss_g']:.3f}), "
              f"ours {ts_ours[-1]:.3f} s (loss {float(m['loss']):.3f})", flush=True)

    med_official = float(np.median(ts_official[1:]))
    med_ours = float(np.median(ts_ours[1:]))
    if official.official_order:
        notes.append("official update order (D step, then G backward) ran unchanged")
    else:
        notes.append("the official order loss_d.backward(); optimizerD.step(); loss_g.backward() fails on "
                     f"current PyTorch ({official.order_error!r}): G's backward needs D's weights, which the "
                     "D step changed in place (seen on the warm-up step, which then ran again). Run instead: "
                     "loss_d.backward(); loss_g.backward(inputs=G params); optimizerD.step(); optimizerG.step() "
                     "— the same forward work, G's GAN gradient from the D before its update (as ours), D's "
                     "weight gradients from loss_d alone")
    notes += [
        "the official GRU's Dropout2d on 5-D volumes warns on current PyTorch but still drops whole channels "
        "(warning silenced)",
        "IntegrationNet's TensorBoard figures of its gates (every 100th call) are skipped "
        "(counter set to 1 each step); the loop's add_scalar / add_image logging is left out",
        "the first step of each is a warm-up, left out of the medians; steps alternate official, ours",
        f"process pinned to {len(os.sched_getaffinity(0))} CPU(s); torch.set_num_threads({args.threads}); "
        "XLA uses its default pool on those CPUs",
        "shared machine with background jobs: see loadavg; single run, medians",
    ]
    res = {
        "command": " ".join(["python", "experiments/bench_deepvoxels/official.py",
                             *(sys.argv[1:] if argv is None else argv)]),
        "widths": args.widths,
        "official_step_s": med_official, "ours_step_s": med_ours, "ratio_official_over_ours": med_official / med_ours,
        "official_step_times_s": ts_official, "ours_step_times_s": ts_ours,
        "official_geometry_s": float(np.median(geometry[1:])), "official_geometry_times_s": geometry,
        "official_valid_samples": {"lift": info[-1]["valid_lift"], "proj": info[-1]["valid_proj"]},
        "ours_compile_s": compile_s, "repeats": args.repeats, "threads": args.threads,
        "parameters": {"official": n_official, "ours": n_ours},
        "config_ours": {k: getattr(mc, k) for k in ("image_size", "feature_size", "grid_resolution", "grid_features",
                                                    "nf0", "max_features", "occlusion_features", "occlusion_levels",
                                                    "disc_features", "disc_layers", "conv3d_impl", "blocks",
                                                    "occlusion_widths")}
        | {"depth_planes": mc.depth_planes, "grid_side": mc.grid_side},
        "config_mapping": mapping,
        "versions": {"torch": torch.__version__, "jax": jax.__version__, "python": sys.version.split()[0]},
        "backend": jax.default_backend(), "cpu_count": os.cpu_count(), "machine": machine_info(),
        "loadavg": {"start": load_start, "end": os.getloadavg()},
        "notes": notes,
    }
    args.out.write_text(json.dumps(res, indent=2))
    print(json.dumps({k: res[k] for k in ("official_step_s", "ours_step_s", "ratio_official_over_ours", "loadavg",
                                          "notes")}, indent=2))


if __name__ == "__main__":
    main()
