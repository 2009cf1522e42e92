// esm op: channel_shuffle (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/ops/channel_shuffle.h directly"
#endif
