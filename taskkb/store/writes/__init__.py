"""Writing: :class:`Transaction`, one all-or-nothing write, in parts by responsibility.

* :mod:`~taskkb.store.writes.tasks`: task rows (a batch planned against what is stored,
  written, moved between files, pruned, removed); :class:`Transaction` itself;
* :mod:`~taskkb.store.writes.texts`: the source texts, stored once per distinct text;
* :mod:`~taskkb.store.writes.vectors`: vectors, models and sub-tree references;
* :mod:`~taskkb.store.writes.base`: the state they share.
"""

from taskkb.store.writes.tasks import Transaction

__all__ = ["Transaction"]
