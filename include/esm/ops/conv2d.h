// esm op: conv2d (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv2d.h directly"
#endif
