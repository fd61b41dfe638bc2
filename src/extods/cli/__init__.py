"""The command line: ``extods``, ``extods-coordinator`` and ``extods-agent``.

A command's module imports the package's working modules inside the command's function, not at the top:
``extods`` builds its parser from every command module, so a top-level import would load the server side
(cvxpy, scikit-learn, OpenDSS, matplotlib) for ``extods --help`` and for a light install that has only the
agent (``extods-agent`` imports nothing of the server side; tests/test_light_install.py checks it).
"""
