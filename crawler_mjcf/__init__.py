"""MuJoCo model of Kimura's two-link arm crawling robot.

``MODEL_PATH`` is the default model (``crawler.xml``, shipped as package data);
:func:`build` makes variants of it (link lengths, masses, floor friction, an
N-link arm) and returns their MJCF text.
"""

from __future__ import annotations

from pathlib import Path

MODEL_PATH: Path = Path(__file__).resolve().parent / "crawler.xml"

from crawler_mjcf.builder import DEFAULT_N_LINKS, build  # noqa: E402  (needs MODEL_PATH)

__all__ = ["MODEL_PATH", "DEFAULT_N_LINKS", "build"]
