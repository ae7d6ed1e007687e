"""Shared foundations: errors, validators, config trees, the runtime policy, files."""
