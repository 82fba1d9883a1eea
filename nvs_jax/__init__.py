"""nvs_jax: DeepVoxels, SynSin and RGBD-GAN on shared, pure-functional rendering ops."""

__version__ = "0.1.0"
