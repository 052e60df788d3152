"""Embedding methods: trees -> vectors, in batches.

``word`` is the paper's Eq. (1)-(3) (word vectors aggregated over the tree); ``sentence`` is its
Alg. 2 (the executed actions as one sentence through a sentence encoder); ``typed`` is the word
method with node semantics (Fallback, Parallel, decorators, conditions) bound in by roles.
"""

from __future__ import annotations

from typing import Any

from taskkb.errors import TaskKBError
from taskkb.methods.base import EmbeddingBatch, EmbeddingMethod

METHOD_NAMES = ("word", "sentence", "typed")


def get_method(name: str, model: str | None = None, **params: Any) -> EmbeddingMethod:
    """A method by name; ``model`` is a word-vector or sentence-encoder spec (default models
    when ``None``); other keyword arguments go to the method (e.g. ``decay``, ``rule``)."""
    if name == "word":
        from taskkb.methods.word import WordMethod

        vectors = None
        if model is not None:
            from taskkb.encoders import load_word_vectors

            vectors = load_word_vectors(model)
        return WordMethod(vectors=vectors, **params)
    if name == "typed":
        from taskkb.methods.typed import TypedMethod

        vectors = None
        if model is not None:
            from taskkb.encoders import load_word_vectors

            vectors = load_word_vectors(model)
        return TypedMethod(vectors=vectors, **params)
    if name == "sentence":
        from taskkb.methods.sentence import SentenceMethod

        encoder = None
        if model is not None:
            from taskkb.encoders import load_sentence_encoder

            encoder = load_sentence_encoder(model)
        return SentenceMethod(encoder=encoder, **params)
    raise TaskKBError(f"unknown method {name!r}: choose one of {', '.join(METHOD_NAMES)}")


__all__ = ["METHOD_NAMES", "EmbeddingBatch", "EmbeddingMethod", "get_method"]
