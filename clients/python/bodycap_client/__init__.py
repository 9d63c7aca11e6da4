"""bodycap-client: talk to a bodycap server without importing any of it."""
