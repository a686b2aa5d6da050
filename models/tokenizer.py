"""A small word-level tokenizer built from the task vocabulary, saved with the checkpoint."""

from __future__ import annotations

import re
from typing import Iterable

import torch

PAD, UNK = "<pad>", "<unk>"
_WORD = re.compile(r"[a-z0-9]+")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


def build_vocab(texts: Iterable[str]) -> tuple[str, ...]:
    """Sorted vocabulary of every word in `texts`, after the pad and unknown tokens."""
    seen = sorted({w for t in texts for w in words(t)})
    return (PAD, UNK, *seen)


class Tokenizer:
    def __init__(self, vocab: tuple[str, ...], max_len: int):
        if vocab[:2] != (PAD, UNK):
            raise ValueError(f"vocab must start with {PAD!r}, {UNK!r}")
        self.vocab, self.max_len = tuple(vocab), max_len
        self.index = {w: i for i, w in enumerate(self.vocab)}

    def unread(self, text: str) -> tuple[list[str], int]:
        """What of `text` the policy does not see: its words outside the vocabulary (read as
        <unk>), and how many words fall past max_len."""
        ws = words(text)
        return [w for w in ws if w not in self.index], max(0, len(ws) - self.max_len)

    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, max_len) token ids and (B, max_len) bool padding mask (True = padding)."""
        ids = torch.zeros(len(texts), self.max_len, dtype=torch.long)
        for b, t in enumerate(texts):
            toks = [self.index.get(w, 1) for w in words(t)][: self.max_len]
            ids[b, : len(toks)] = torch.tensor(toks, dtype=torch.long)
        pad = ids == 0
        pad[:, 0] = False  # an empty instruction still has one (pad) token to attend to
        return ids, pad
