"""Robust control invariant sets C (Section III-B): the exact maximal set (:mod:`.exact`) with its
certificate, the tube inner approximation (:mod:`.tube`) with its own, the choice between them
(:mod:`.planner`), constraints between samples (:mod:`.intersample`) and the transition sets of a
contract switch (:mod:`.transition`)."""
