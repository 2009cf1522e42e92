// esm: the library's semantic version (the one place it is defined).
#pragma once

#define ESM_VERSION_MAJOR 0
#define ESM_VERSION_MINOR 1
#define ESM_VERSION_PATCH 0
#define ESM_VERSION_STRING "0.1.0"
