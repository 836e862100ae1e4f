"""mpskills: policy learning for motor skills (Peters & Schaal, ICONIP 2007) in PyTorch."""

__version__ = "0.1.0"
