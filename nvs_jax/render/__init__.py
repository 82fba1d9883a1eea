"""Shared rendering ops: pure `jnp` functions, no flax, no state.

`splat` (SynSin's soft point splatting), `voxels` (DeepVoxels' lift / project / occlusion) and
`warp` (RGBD-GAN's warp and consistency loss). Import the submodules directly.
"""
