"""Fast paths: the same results as the readable formulations elsewhere in the library, in less
time or memory. Nothing here is needed to follow the paper.

- `fast`: Eq. 3's deformable attention core by `F.embedding_bag` with a custom backward
  (`VoxFormerConfig.attention_core = "fast"`, the default);
- `compiled`: the same core as a C++ CPU kernel built on first use (`csrc/deformable_core.cpp`,
  `attention_core = "compiled"`), the fast path where it cannot be built;
- `Dropout`: inverted dropout with a 16-bit mask, the stage-2 layers' dropout.

`attention_core` holds the readable formulation of Eq. 3 that both cores are tested against.
"""

from voxformer_edu.ops import compiled, fast
from voxformer_edu.ops.dropout import Dropout

__all__ = ["Dropout", "compiled", "fast"]
