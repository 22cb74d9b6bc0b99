"""Baseline fusion policies: no fusion, late, intermediate (metadata-blind), CoAlign, metadata router."""

from baselines.simple import CoAlignPolicy, IntermediateFusion, LateFusion, MetadataRouter, NoFusion

__all__ = ["CoAlignPolicy", "IntermediateFusion", "LateFusion", "MetadataRouter", "NoFusion"]
