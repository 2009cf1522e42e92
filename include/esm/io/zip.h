// esm io: zip (placeholder: being written)
#pragma once
#ifndef ESM_INSIDE_ESM_H
#error "include <esm/esm.h>, not esm/io/zip.h directly"
#endif
