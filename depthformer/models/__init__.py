"""Networks of DESIGN §2."""
