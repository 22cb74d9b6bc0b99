"""Baseline fusion policies (NoFusion, LateFusion, IntermediateFusion, CoAlign); see DESIGN.md."""
