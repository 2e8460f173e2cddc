"""PointSt3R network: definition, checkpoint loading, ONNX export, reference tracker, training."""
__version__ = "0.1.0"
