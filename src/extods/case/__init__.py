"""A case on the coordinator side: its configuration, the prepared case, the verifier's bounds, file validation,
and the one builder of a coordinator machine."""
