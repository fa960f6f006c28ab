"""A random-weight MoGe-2 built from its own config (a ViT-S/14 encoder, narrow heads, few tokens),
saved as a checkpoint in MoGe's format, for tests of the real loading and inference code."""

from __future__ import annotations

from pathlib import Path

# MoGe-2's architecture (configs/train/v2.json of the authors) at the smallest widths: the ViT-S/14
# DINOv2 backbone, 4 intermediate layers, 5-level neck and heads, metric scale head, few tokens.
TINY_MOGE2_CONFIG = {
    "encoder": {"backbone": "dinov2_vits14", "intermediate_layers": [2, 5, 8, 11], "dim_out": 64},
    "neck": {"dim_in": [66, 2, 2, 2, 2], "dim_out": None, "dim_res_blocks": [64, 32, 32, 32, 32],
             "num_res_blocks": [0, 1, 1, 1, 0], "res_block_in_norm": "none", "res_block_hidden_norm": "none",
             "resamplers": ["conv_transpose", "conv_transpose", "conv_transpose", "bilinear"]},
    "points_head": {"dim_in": [64, 32, 32, 32, 32], "dim_out": [None, None, None, None, 3],
                    "dim_res_blocks": [64, 32, 32, 32, 32], "num_res_blocks": [0, 0, 0, 0, 0],
                    "res_block_in_norm": "none", "res_block_hidden_norm": "none",
                    "resamplers": ["conv_transpose", "conv_transpose", "conv_transpose", "bilinear"]},
    "mask_head": {"dim_in": [64, 32, 32, 32, 32], "dim_out": [None, None, None, None, 1],
                  "dim_res_blocks": [64, 32, 32, 32, 32], "num_res_blocks": [0, 0, 0, 0, 0],
                  "res_block_in_norm": "none", "res_block_hidden_norm": "none",
                  "resamplers": ["conv_transpose", "conv_transpose", "conv_transpose", "bilinear"]},
    "scale_head": {"dims": [384, 64, 1]},
    "remap_output": "exp",
    "num_tokens_range": [64, 128],
}


def save_tiny_moge2(path: Path, seed: int = 0, mask_logit: float | None = 8.0, log_scale: float | None = None) -> Path:
    """Build the tiny MoGe-2 with random weights (``seed``) and save ``{"model_config", "model"}`` to
    ``path``. ``mask_logit`` fixes the validity head's output (its last layer's weights 0, bias the
    logit; None leaves it random); ``log_scale`` likewise fixes the metric scale head's log output."""
    import torch
    from moge.model.v2 import MoGeModel

    torch.manual_seed(seed)
    model = MoGeModel(**TINY_MOGE2_CONFIG)
    with torch.no_grad():
        if mask_logit is not None:
            last = model.mask_head.output_blocks[-1]
            last.weight.zero_()
            last.bias.fill_(mask_logit)
        if log_scale is not None:
            last = model.scale_head[-1]
            last.weight.zero_()
            last.bias.fill_(log_scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model_config": TINY_MOGE2_CONFIG, "model": model.state_dict()}, path)
    return path
