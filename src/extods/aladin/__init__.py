"""ALADIN on the area QPs (Houska, Frasch, Diehl 2016): the second coordination scheme beside consensus ADMM.

``sensitivity``: the agent's condensed curvature of its proximal local solution onto its shared entries.
``coupled``: the coordinator's coupled QP over every area's answer and the dual update (``AladinState``,
the same interface as ``extods.admm.consensus.ConsensusState``). docs/coordination.md has the method.
"""
