"""Reproductions of published experiments (`pds experiment`)."""
