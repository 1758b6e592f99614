"""Inference copies of a network with every BatchNorm folded into the convolution before it.

An eval-mode BatchNorm is an affine map per channel, so a convolution followed by one is a single convolution
with scaled weights and a bias: one pass over the feature map instead of two, equal to float rounding. The
copy is made once and again whenever a weight or running statistic changes (optimiser steps,
``load_state_dict``, ``.to``), and it is not a submodule: state dicts and parameter counts do not see it.
"""

from __future__ import annotations

import copy
import itertools

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


class FoldsBatchNorms(nn.Module):
    """Base of a module that runs, under ``torch.inference_mode`` with every BatchNorm in eval mode, a copy of
    itself with the BatchNorms folded (:meth:`runner`). Subclasses name the pairs (:meth:`conv_batchnorm_pairs`)."""

    _folded: tuple[tuple, FoldsBatchNorms] | None = None  # (weights key, folded copy)

    def conv_batchnorm_pairs(self) -> list[tuple[nn.Module, str, str]]:
        """``(parent, convolution's name, BatchNorm's name)`` of every convolution whose output goes straight
        into a BatchNorm (both attributes of ``parent``)."""
        raise NotImplementedError

    def runner(self) -> FoldsBatchNorms:
        """The module to run: the folded copy where it computes the same function, this one otherwise."""
        key = self._foldable_key()
        return self if key is None else self.folded(key)

    def folded(self, key: tuple | None = None) -> FoldsBatchNorms:
        """The folded copy (a second copy of the convolution weights: 34 MiB for ResNet-50 to layer3, 2.4 MiB for
        XFeat), made again if the weights changed.
        ``key``: the weights' key if the caller has it (:meth:`_weights_key`)."""
        key = key or self._weights_key()
        held = self._folded  # read once: threads sharing the model may replace it meanwhile
        if held is None or held[0] != key:
            self._folded = held = None  # the old copy goes before the new one is made
            with torch.inference_mode(False), torch.no_grad():  # plain tensors, whatever mode calls this
                held = (key, _fold_batchnorms(self))
            self._folded = held
        return held[1]

    def _foldable_key(self) -> tuple | None:
        """The weights' key where :meth:`runner` gives the folded copy, else ``None``."""
        if not torch.is_inference_mode_enabled():
            return None
        if any(m.training for m in self.modules() if isinstance(m, nn.BatchNorm2d)):
            return None
        try:
            return self._weights_key()
        except RuntimeError:  # weights made under inference mode keep no version counter: run them as they are
            return None

    def _weights_key(self) -> tuple:
        """What identifies the current weights: each tensor's storage and in-place version counter."""
        return tuple((t.data_ptr(), t._version) for t in itertools.chain(self.parameters(), self.buffers()))


def _fold_batchnorms(module: FoldsBatchNorms) -> FoldsBatchNorms:
    """A deep copy of ``module`` whose convolutions absorb the BatchNorm after them (then ``nn.Identity``)."""
    folded = copy.deepcopy(module).eval()  # a frozen-BatchNorm trunk may be in train mode
    folded._folded = None
    for parent, conv, bn in folded.conv_batchnorm_pairs():
        if isinstance(getattr(parent, bn), nn.BatchNorm2d):  # not where a user already fused or removed it
            setattr(parent, conv, fuse_conv_bn_eval(getattr(parent, conv), getattr(parent, bn)))
            setattr(parent, bn, nn.Identity())
    return folded
