"""exo_train: gait-phase estimation models, training, evaluation and ONNX export."""

__version__ = "0.1.0"
