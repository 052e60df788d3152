"""taskkb: a vector-search knowledge base of robot tasks written as behavior trees.

Implements Cao & Lee, "Behavior-Tree Embeddings for Robot Task-Level Knowledge".
Heavy modules (numpy models, gensim, FAISS) are imported lazily by the modules that need them.
"""

from __future__ import annotations

__version__ = "0.1.0"
