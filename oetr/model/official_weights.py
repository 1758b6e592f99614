"""The official OETR state dict (TencentYoutuResearch/ImageMatching-OETR), read into the keys of
:class:`oetr.model.official.OfficialOETR`.

What the official code saves: ``torch.save(model.state_dict())`` of the official
``OETR``, flat, with or without DDP's ``module.`` prefix. It holds the whole torchvision ResNet-50 under
``backbone.encoder`` and aliases of its stem and layer1..3 under ``backbone.layer0..3``; layer4, ``fc``, the
aliases, the four projections every official decoder layer carries and never runs, and a ``pos_encoding.pe``
buffer (absent from files saved as non-persistent) are dropped, not kept in memory (an alias only once it is found
to be the tensor it names). Every other key is renamed (:data:`RENAMES`) and then checked as any checkpoint's
weights are (:func:`oetr.model.checkpoint.check_weights`: every key there, shapes, dtypes, finite values); a key
the official layout does not have is refused.
"""

from __future__ import annotations

import re

import torch

DDP_PREFIX = "module."
# What the official state dict holds and the network here does not run: checked, then dropped.
DROPPED = (
    r"backbone\.layer[0-3]\..+",  # aliases of backbone.encoder's stem and layers (one tensor, two names)
    r"backbone\.encoder\.(layer4|fc)\..+",  # the ResNet-50 beyond layer3
    r"transformer\.decoder\.layers\.\d+\.(q_proj|k_proj|v_proj|merge)\.weight",  # built by every layer, never run
    r"pos_encoding\.pe",  # the position buffer, where it was saved
)
# Official key -> key here, in order (the first match renames).
RENAMES = (
    (r"backbone\.encoder\.", "backbone."),
    (r"patchmerging\.norm\.", "msf.norm."),
    (r"patchmerging\.reductions\.", "msf.branches."),
    (r"input_proj2\.", "msf.fuse."),
    (r"transformer\.encoder\.(\d+)\.", None),  # even: self layers, odd: cross layers (see _encoder_key)
    (r"transformer\.decoder\.layers\.", "decoder.layers."),
    (r"heatmap_conv\.0\.", "center_head.conv."),
    (r"heatmap_conv\.1\.", "center_head.norm."),
    (r"heatmap_conv\.3\.", "center_head.logits."),
    (r"tlbr_reg\.", "box_head."),
    (r"query_embed([12])\.weight", None),  # [1, C] embeddings -> [1, 1, C] queries (see _query_key)
    (r"input_proj\.", "input_proj."),
)
ENCODER_NAMES = {"pre_norm_q": "norm_x", "pre_norm_kv": "norm_source", "norm2": "norm_mlp"}
# Keys only the official layout has (an official file is told apart from a toolkit checkpoint by them).
MARKERS = ("transformer.encoder.0.q_proj.weight", "patchmerging.norm.weight", "backbone.encoder.conv1.weight")


class RenamedState(dict):
    """A state dict whose keys were renamed: ``original`` maps each key to the file's name of it (for messages)."""

    def __init__(self):
        super().__init__()
        self.original: dict[str, str] = {}


def is_official_state_dict(state: dict) -> bool:
    """Whether ``state`` (a checkpoint file's top-level dict) is an official OETR state dict."""
    keys = {k[len(DDP_PREFIX) :] if k.startswith(DDP_PREFIX) else k for k in state if isinstance(k, str)}
    return all(marker in keys for marker in MARKERS)


def toolkit_state_dict(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The official state dict ``state`` (see the module docstring) in the keys of :class:`OfficialOETR`.

    Raises:
        ValueError: a key the official layout does not have, an alias that differs from its tensor, or a value
            that is not a tensor (naming it).
    """
    if any(k.startswith(DDP_PREFIX) for k in state):
        if not all(k.startswith(DDP_PREFIX) for k in state):
            raise ValueError("some keys carry DDP's 'module.' prefix and some do not")
        state = {k[len(DDP_PREFIX) :]: v for k, v in state.items()}
    if bad := next((k for k, v in state.items() if not isinstance(v, torch.Tensor)), None):
        raise ValueError(f"{bad} is not a tensor")
    renamed = RenamedState()
    for key, tensor in state.items():
        if any(re.fullmatch(pattern, key) for pattern in DROPPED):
            _check_alias(state, key, tensor)
            continue
        new = _renamed(key)
        if new is None:
            raise ValueError(f"{key}: not a key of the official OETR network")
        renamed[new] = tensor.reshape(1, 1, -1) if new.startswith("query") else tensor
        renamed.original[new] = key
    return renamed


def _renamed(key: str) -> str | None:
    for pattern, replacement in RENAMES:
        match = re.match(pattern, key)
        if match is None:
            continue
        rest = key[match.end() :]
        if pattern.startswith(r"transformer\.encoder"):
            index = int(match.group(1))
            name, _, tail = rest.partition(".")
            layers = "self_layers" if index % 2 == 0 else "cross_layers"
            return f"encoder.{layers}.{index // 2}.{ENCODER_NAMES.get(name, name)}.{tail}".rstrip(".")
        if pattern.startswith("query"):
            return None if rest else f"query{int(match.group(1)) - 1}"
        return replacement + rest
    return None


def _check_alias(state: dict[str, torch.Tensor], key: str, tensor: torch.Tensor) -> None:
    """An alias ``backbone.layerN.*`` must be the tensor it names under ``backbone.encoder`` (they are one
    tensor saved twice)."""
    match = re.fullmatch(r"backbone\.layer([0-3])\.(.+)", key)
    if match is None:
        return
    stage, rest = int(match.group(1)), match.group(2)
    # layer0 = Sequential(conv1, bn1, relu); layer1 = Sequential(maxpool, layer1): their indices name the modules.
    if stage == 0:
        index, _, tail = rest.partition(".")
        original = f"backbone.encoder.{'conv1' if index == '0' else 'bn1'}.{tail}"
    elif stage == 1:
        original = f"backbone.encoder.layer1.{rest.partition('.')[2]}"
    else:
        original = f"backbone.encoder.layer{stage}.{rest}"
    other = state.get(original)
    if other is None or other.shape != tensor.shape or not torch.equal(other, tensor):
        raise ValueError(f"{key}: an alias of {original}, but not the same tensor")
