"""The oracle: every kernel's math in plain torch, written for clarity.

Nothing here is fast or clever; each function is the textbook formula the
corresponding kernel implements, so that tests can compare values and, through
torch autograd, gradients. Sections follow the stages in kernels/.
"""

import torch
