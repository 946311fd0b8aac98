"""The torch oracle (imports torch): references and autograd ops for tests."""
