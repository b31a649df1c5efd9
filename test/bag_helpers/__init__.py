"""Helper processes and fixtures for test_bag.py (kept out of test/conftest.py)."""
