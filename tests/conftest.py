"""Suite-wide test settings.

One intra-op thread: on the project's 2-core machines several threads spin against each other and
against DataLoader workers, which made some tests ten times slower. Set here, for the tests only:
the library itself sets no thread globals.
"""

import torch

torch.set_num_threads(1)
