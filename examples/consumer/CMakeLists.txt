# A project of your own that uses esm. Three ways to get esm:
#
#   installed:        cmake -S . -B build -DCMAKE_PREFIX_PATH=/where/esm/is/installed
#   source tree:      cmake -S . -B build -DESM_SOURCE_DIR=/path/to/esm        (add_subdirectory)
#   FetchContent:     cmake -S . -B build -DESM_FETCH=ON [-DESM_GIT_URL=... -DESM_GIT_TAG=...]
#
# then: cmake --build build && ./build/esm-consumer LEFT RIGHT CALIB DEPTH.pfm [WEIGHTS]
cmake_minimum_required(VERSION 3.16)
project(esm_consumer LANGUAGES CXX)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release)
endif()

set(ESM_SOURCE_DIR "" CACHE PATH "esm source tree to add_subdirectory() instead of find_package(esm)")
option(ESM_FETCH "Fetch esm with FetchContent instead of find_package(esm)" OFF)

if(ESM_SOURCE_DIR)
  add_subdirectory("${ESM_SOURCE_DIR}" esm)      # only esm::esm: esm's tests and tools stay off
elseif(ESM_FETCH)
  include(FetchContent)
  set(ESM_GIT_URL "" CACHE STRING "git URL of esm")
  set(ESM_GIT_TAG "main" CACHE STRING "git tag or commit of esm")
  FetchContent_Declare(esm GIT_REPOSITORY "${ESM_GIT_URL}" GIT_TAG "${ESM_GIT_TAG}")
  FetchContent_MakeAvailable(esm)
else()
  find_package(esm 0.1 REQUIRED)
endif()

add_executable(esm-consumer main.cpp)
target_link_libraries(esm-consumer PRIVATE esm::esm)
