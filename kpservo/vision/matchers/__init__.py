"""Per-frame matchers (re-identification): SIFT, ORB, XFeat (+ mutual NN or LighterGlue)."""

from __future__ import annotations

from kpservo.vision.matchers.crop import CropMatcher
from kpservo.vision.matchers.orb import OrbMatcher
from kpservo.vision.matchers.protocol import Features, Matcher, MatcherBase, Matches
from kpservo.vision.matchers.sift import SiftMatcher

__all__ = [
    "CropMatcher",
    "Features",
    "Matcher",
    "MatcherBase",
    "Matches",
    "OrbMatcher",
    "SiftMatcher",
    "XFeatMatcher",
    "LighterGlueMatcher",
    "make_matcher",
]

MATCHERS = ("sift", "orb", "xfeat", "xfeat+lighterglue")


def __getattr__(name: str):
    # torch is imported only when an XFeat matcher is asked for.
    if name == "XFeatMatcher":
        from kpservo.vision.matchers.xfeat import XFeatMatcher

        return XFeatMatcher
    if name == "LighterGlueMatcher":
        from kpservo.vision.matchers.lighterglue import LighterGlueMatcher

        return LighterGlueMatcher
    raise AttributeError(name)


def make_matcher(name: str, **kwargs) -> MatcherBase:
    """A matcher by name: ``sift``, ``orb``, ``xfeat`` (mutual NN), ``xfeat+lighterglue``."""
    if name == "sift":
        return SiftMatcher(**kwargs)
    if name == "orb":
        return OrbMatcher(**kwargs)
    if name == "xfeat":
        from kpservo.vision.matchers.xfeat import XFeatMatcher

        return XFeatMatcher(matcher="mnn", **kwargs)
    if name in ("xfeat+lighterglue", "lighterglue"):
        from kpservo.vision.matchers.xfeat import XFeatMatcher

        return XFeatMatcher(matcher="lighterglue", **kwargs)
    raise ValueError(f"unknown matcher {name!r}; use one of {MATCHERS}")
