"""torchperiscope: occlusion-based computational periscopy in PyTorch."""

__version__ = "0.1.0"
