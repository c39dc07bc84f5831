"""The shipped weights, each with its manifest beside it (sha256, recipe, data, metrics;
skyline_common/manifest.py checks it at load). Paths only: importing this loads nothing."""

from pathlib import Path

MODELS = Path(__file__).resolve().parent
SURFEL_REG = MODELS / "surfel_reg.pt"  # registration: the surfel group-equivariant model
FOCDEPTHFORMER = MODELS / "focdepthformer.pt"  # depth from a focal stack
WAVELET_AE = MODELS / "wavelet_ae.pt"  # the wavelet prior of the triplane SDF
