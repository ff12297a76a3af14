"""Word-level instruction vocabulary: our instructions are templated, so words are enough."""

from __future__ import annotations

import re

import torch

PAD, UNK = "<pad>", "<unk>"
_WORD = re.compile(r"[a-z0-9]+")
_WRAPPED = re.compile(r"^NonTensorData\(data=(.*), batch_size=.*\)$", re.S)


def clean_instruction(text) -> str:
    """The plain string of an instruction (unwraps tensordict `NonTensorData` and its repr)."""
    text = str(getattr(text, "data", text))
    m = _WRAPPED.match(text)
    return m.group(1) if m else text


def words(text) -> list[str]:
    return _WORD.findall(clean_instruction(text).lower())


def build_vocab(instructions: list[str]) -> list[str]:
    """`[<pad>, <unk>, sorted words...]` over the training instructions."""
    return [PAD, UNK] + sorted({w for s in instructions for w in words(s)})


def tokenize(texts: list[str], vocab: list[str], max_words: int) -> torch.Tensor:
    """int64 [len(texts), max_words]: word ids (unknown words -> <unk>), right-padded with <pad>=0."""
    index = {w: i for i, w in enumerate(vocab)}
    out = torch.zeros(len(texts), max_words, dtype=torch.long)
    for row, text in enumerate(texts):
        ids = [index.get(w, 1) for w in words(text)][:max_words]
        if ids:
            out[row, : len(ids)] = torch.tensor(ids)
    return out


__all__ = ["PAD", "UNK", "build_vocab", "clean_instruction", "tokenize", "words"]
