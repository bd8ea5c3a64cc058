"""Encoders (onnxruntime, PCA), the autoencoder and its training (torch)."""

from __future__ import annotations
