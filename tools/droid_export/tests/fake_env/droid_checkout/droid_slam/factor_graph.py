"""Stand-in for DROID's factor_graph module (tests only): the hooks import it by name."""

from droid_export.tests.fake_droid import FakeFactorGraph as FactorGraph

__all__ = ["FactorGraph"]
