"""Paths of the checkout for the test modules, wherever they sit in the tests/ tree (importable
because tests/ is on sys.path)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
TINY = BAGS / "tiny.mcap"
