// esm op: conv_transpose3d (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv_transpose3d.h directly"
#endif
