"""The bottom of the package: the one-line error messages for the files a person writes (``validation``).

Every layer may import it; it imports nothing of extods.
"""
