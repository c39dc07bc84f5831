"""Point-cloud registration (thesis Chapter 4; issue 8)."""
