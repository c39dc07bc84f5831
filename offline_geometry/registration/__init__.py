"""Point-cloud registration (thesis Chapter 4)."""
