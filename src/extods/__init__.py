"""extods: distributed optimal power flow by consensus ADMM over real communication networks."""

__version__ = "0.1.0"
