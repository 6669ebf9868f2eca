"""RugBot companion."""
