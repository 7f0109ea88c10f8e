"""``hybridmech gen``: the run (``run``), what it consists of (``plan``), its workers and
backends (``workers``, ``runners``), its resume journal (``journal``) and disk checks (``disk``)."""

from hybridmech.gen.run import Summary, generate

__all__ = ["Summary", "generate"]
