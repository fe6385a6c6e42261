"""napari-reflao: adaptive optics from reflected light and deep neural networks."""

__version__ = "0.1.0"
