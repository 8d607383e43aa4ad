"""``rigd identify physics``: grey-box identification of the pneumatic model.

See docs/identification.md, "The twin"."""
