"""vdepth: unsupervised video depth from ego-motion and disparity consensus."""
__version__ = "0.1.0"
