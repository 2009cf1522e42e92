// esm op: conv_transpose2d (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv_transpose2d.h directly"
#endif
