// esm op: cost_volume (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/cost_volume.h directly"
#endif
