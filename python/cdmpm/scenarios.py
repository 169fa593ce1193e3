"""Reference scenarios (SPEC section 5): placeholder, filled in below."""
