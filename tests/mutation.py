"""Deliberately broken kernel variants, to show that a test can fail."""

from clnerf.runtime import kernel_dir


def mutated_source(filename: str, old: str, new: str) -> str:
    """Text of kernels/<filename> with the one occurrence of ``old`` replaced.

    Fails loudly if ``old`` is not there exactly once, so a mutation test
    cannot silently become a test of the unmodified kernel.
    """
    text = (kernel_dir() / filename).read_text()
    count = text.count(old)
    assert count == 1, f"mutation target {old!r} occurs {count} times in {filename}"
    return text.replace(old, new)
