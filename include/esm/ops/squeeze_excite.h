// esm op: squeeze_excite (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/squeeze_excite.h directly"
#endif
