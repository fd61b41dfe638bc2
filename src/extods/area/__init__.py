"""The agent's compute side: an area's configuration payload and the worker that builds and solves its problem.

Light by design (an agent on a Raspberry Pi installs no server side): nothing here imports cvxpy, scikit-learn,
networkx, OpenDSS or matplotlib.
"""
