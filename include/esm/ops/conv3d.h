// esm op: conv3d (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/conv3d.h directly"
#endif
