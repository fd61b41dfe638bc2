"""The QP solver's vocabulary, owned by the model side (``extods.model.area`` solves with Clarabel).

A package of its own at the bottom of the layers, so that the protocol core, which imports nothing of
``extods.model``, accepts an area's update by the same set the agent's model trusts its solves by.
"""

#: Clarabel's statuses of a usable solution (docs/protocol.md: another solver maps its "optimal" and
#: "optimal, reduced accuracy" to these)
SOLVED_STATUSES: frozenset[str] = frozenset({"Solved", "AlmostSolved"})
