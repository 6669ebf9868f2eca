"""Frozen SigLIP image embeddings (paper §2.5): ``google/siglip-base-patch16-224``, 768-d per frame.

The embedding is SigLIP's image feature -- the vision tower's attention-pooled output, exactly
``SiglipModel.get_image_features`` -- computed with only the vision tower loaded
(``SiglipVisionModel``), under ``torch.inference_mode``, in batches. Resizing and normalisation
are the model's own image processor's (``preprocessor_config.json`` in the weights directory).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.vision import weights as W
from rugbot.vision.store import Features, cached_features

EXPECTED = "google/siglip-base-patch16-224 (a SigLIP checkpoint saved with save_pretrained / huggingface-cli download)"
MODEL_TYPES = ("siglip", "siglip_vision_model")

# Forward passes run in this process (batches): lets a test see that a cached call did not run the model.
FORWARD_BATCHES = 0


class SiglipEncoder:
    """A loaded, frozen SigLIP vision tower and its image processor; ``encoder(images) -> (b, D)``."""

    def __init__(self, model_dir: str | Path):
        import torch
        from transformers import AutoImageProcessor, SiglipVisionModel

        self.model_dir = Path(model_dir)
        W.read_config(self.model_dir, EXPECTED, MODEL_TYPES)
        with W.offline():
            try:
                self.processor = AutoImageProcessor.from_pretrained(self.model_dir, local_files_only=True)
            except Exception as e:  # noqa: BLE001 - any failure is reported in one line
                raise W.broken(self.model_dir, "image processor (preprocessor_config.json)", EXPECTED, e) from None
            try:
                self.model, info = SiglipVisionModel.from_pretrained(
                    self.model_dir, local_files_only=True, output_loading_info=True, dtype=torch.float32)
            except Exception as e:  # noqa: BLE001
                raise W.broken(self.model_dir, "weights", EXPECTED, e) from None
        missing = [k for k in info.get("missing_keys", []) if k]
        if missing:
            raise W.WeightsError(f"{self.model_dir}: weights lack {len(missing)} vision-tower tensor(s) "
                                 f"(e.g. {sorted(missing)[0]}); expected {EXPECTED}")
        self.model.eval().requires_grad_(False)
        self.dim = int(self.model.config.hidden_size)

    def __call__(self, images) -> np.ndarray:
        import torch

        global FORWARD_BATCHES
        px = self.processor(images=list(images), return_tensors="pt")["pixel_values"]
        with torch.inference_mode():
            out = self.model(pixel_values=px.to(torch.float32)).pooler_output   # (b, D)
        FORWARD_BATCHES += 1
        return out.float().cpu().numpy()


def embeddings(model_dir: str | Path, frames: pd.DataFrame, batch_size: int = 32, progress: bool = True) -> Features:
    """SigLIP embeddings of every row of ``frames`` (cached; the key is the weights' fingerprint and the frames).

    Raises :class:`~rugbot.vision.weights.WeightsMissing` / ``WeightsError`` (one line) before any work.
    """
    model_dir = Path(model_dir)
    W.read_config(model_dir, EXPECTED, MODEL_TYPES)
    key = {"weights": W.fingerprint(model_dir), "output": "pooler_output"}
    return cached_features("siglip", key, frames, lambda: SiglipEncoder(model_dir), batch_size=batch_size,
                           progress=progress, desc="SigLIP embeddings")
