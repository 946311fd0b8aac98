"""Statistical checks for the tests of random draws."""

import numpy as np
import torch


def uniform_chi2_pvalue(counts) -> float:
    """p-value of Pearson's chi-square test that ``counts`` (one per bin) come
    from equally likely bins: Q(k/2, X^2/2) with k = bins - 1 degrees of freedom."""
    counts = np.asarray(counts, dtype=np.float64)
    expected = counts.sum() / counts.size
    statistic = ((counts - expected) ** 2 / expected).sum()
    dof = counts.size - 1
    return float(torch.special.gammaincc(torch.tensor(dof / 2), torch.tensor(statistic / 2)))
