"""Version numbers that derived files record, in a module of their own: a reader checks a
file's version without importing what made it (``taskkb similar --id`` reads the lexical
index without importing the field analysis of :mod:`taskkb.fields`)."""

FIELDS_VERSION = 2
"""What :mod:`taskkb.fields` puts in each field and how it weighs them: bumped whenever that
changes, and an index of another version is rebuilt."""
