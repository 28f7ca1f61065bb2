"""The science alone (``core/``): nothing of the web or database stack is imported, directly or
through a conftest or a support module (``tests/core/test_architecture.py`` holds it)."""
