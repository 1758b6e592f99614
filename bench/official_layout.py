"""The official OETR state dict's layout, made from ``bench/official_oetr.py``'s rendition: what
``torch.save(model.state_dict())`` of the official code writes, for tests and benchmarks of the toolkit's loader
without the authors' file.

The official ``OETR`` (``src/model.py``) registers its modules under other names than the rendition does, and its
``ResnetEncoder`` keeps torchvision's whole ResNet-50 as ``backbone.encoder`` *and* registers its stem and
layer1..3 again as ``backbone.layer0..3`` (``layer0 = Sequential(conv1, bn1, relu)``, ``layer1 =
Sequential(maxpool, layer1)``): ``state_dict()`` saves those tensors under both names, 749 entries for 491
tensors. Its position buffer is non-persistent (not saved). Worked out from the official source, file by file
(``src/model.py``, ``src/models/backbone.py``, ``src/models/transformer.py``).
"""

from __future__ import annotations

import re

import torch

# Rendition key -> official key, in order (the first match renames).
TO_OFFICIAL = (
    (r"backbone\.", "backbone.encoder."),
    (r"msf_norm\.", "patchmerging.norm."),
    (r"msf\.", "patchmerging.reductions."),
    (r"query_embed0\.", "query_embed1."),
    (r"query_embed1\.", "query_embed2."),
    (r"encoder\.(\d+)\.attention\.", r"transformer.encoder.\1."),
    (r"encoder\.", "transformer.encoder."),
    (r"decoder\.(\d+)\.unused\.", r"transformer.decoder.layers.\1."),
    (r"decoder\.(\d+)\.cross_attn\.", r"transformer.decoder.layers.\1.multihead_attn."),
    (r"decoder\.", "transformer.decoder.layers."),
)
# The official backbone's aliases: official encoder prefix -> the alias prefix that names it again.
ALIASES = (
    ("backbone.encoder.conv1.", "backbone.layer0.0."),
    ("backbone.encoder.bn1.", "backbone.layer0.1."),
    ("backbone.encoder.layer1.", "backbone.layer1.1."),
    ("backbone.encoder.layer2.", "backbone.layer2."),
    ("backbone.encoder.layer3.", "backbone.layer3."),
)


def official_key(key: str) -> str:
    """The official name of the rendition's ``key``."""
    for pattern, replacement in TO_OFFICIAL:
        if re.match(pattern, key):
            return re.sub(pattern, replacement, key, count=1)
    return key


def official_state_dict(rendition: dict[str, torch.Tensor], prefix: str = "") -> dict[str, torch.Tensor]:
    """The rendition's state dict as the official code saves it: official names, the aliases (the same tensors),
    each key after ``prefix`` (``"module."``: saved from a DDP wrapper)."""
    state = {official_key(k): v for k, v in rendition.items()}
    for original, alias in ALIASES:
        state.update({alias + k[len(original) :]: v for k, v in list(state.items()) if k.startswith(original)})
    return {prefix + k: v for k, v in state.items()}


def randomized(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """``model`` with every BatchNorm given random statistics and affine parameters, and every other weight kept:
    eval-mode outputs then depend on all of them (fresh BatchNorms are the identity)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                n = module.num_features
                module.running_mean.copy_(torch.randn(n, generator=generator) * 0.1)
                module.running_var.copy_(torch.rand(n, generator=generator) + 0.5)
                module.weight.copy_(torch.rand(n, generator=generator) + 0.5)
                module.bias.copy_(torch.randn(n, generator=generator) * 0.1)
    return model
