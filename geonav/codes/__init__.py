"""Encoders (onnxruntime, PCA), the autoencoder, its training and ONNX export (torch)."""

from __future__ import annotations
