cmake_minimum_required(VERSION 3.16)

file(STRINGS "${CMAKE_CURRENT_SOURCE_DIR}/include/esm/version.h" _esm_ver REGEX "define ESM_VERSION_STRING")
string(REGEX MATCH "[0-9]+\\.[0-9]+\\.[0-9]+" ESM_VERSION "${_esm_ver}")
project(esm VERSION ${ESM_VERSION} LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)

# Built on its own, or inside another project (add_subdirectory / FetchContent)?
# Inside one, esm only defines esm::esm by default: no tests, tools, benchmarks
# or install rules, and the parent's build type is left alone.
if(CMAKE_SOURCE_DIR STREQUAL PROJECT_SOURCE_DIR)
  set(ESM_TOP_LEVEL ON)
else()
  set(ESM_TOP_LEVEL OFF)
endif()
if(ESM_TOP_LEVEL AND NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(ESM_NATIVE "Optimise for this machine's CPU (-march=native); OFF gives a portable build" ON)
option(ESM_BUILD_TESTS "Build the test suite" ${ESM_TOP_LEVEL})
option(ESM_BUILD_EXAMPLES "Build esm-depth, esm-convert and the other tools" ${ESM_TOP_LEVEL})
option(ESM_BUILD_BENCH "Build the benchmarks" ${ESM_TOP_LEVEL})
option(ESM_INSTALL "Generate install rules (headers, tools, CMake package, pkg-config file)" ${ESM_TOP_LEVEL})
option(ESM_SANITIZE "Build with AddressSanitizer + UndefinedBehaviorSanitizer" OFF)
set(ESM_SHARED_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../shared" CACHE PATH "Folder holding shared/data/stereo (real stereo pairs for tests)")

find_package(OpenMP)
find_package(Eigen3 3.3 NO_MODULE)
# xsimd is header-only; use its headers directly (its CMake config drags in xtl).
find_path(ESM_XSIMD_INCLUDE_DIR xsimd/xsimd.hpp)

add_library(esm INTERFACE)
add_library(esm::esm ALIAS esm)
target_include_directories(esm INTERFACE
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:include>)
target_compile_features(esm INTERFACE cxx_std_17)
if(OpenMP_CXX_FOUND)
  target_link_libraries(esm INTERFACE OpenMP::OpenMP_CXX)
endif()
if(ESM_XSIMD_INCLUDE_DIR)
  target_include_directories(esm INTERFACE $<BUILD_INTERFACE:${ESM_XSIMD_INCLUDE_DIR}>)
  target_compile_definitions(esm INTERFACE ESM_HAVE_XSIMD=1)
endif()
# stb (libstb-dev) ships its headers in /usr/include/stb.
find_path(ESM_STB_INCLUDE_DIR stb_image.h PATH_SUFFIXES stb)
if(ESM_STB_INCLUDE_DIR)
  target_include_directories(esm INTERFACE $<BUILD_INTERFACE:${ESM_STB_INCLUDE_DIR}>)
  target_compile_definitions(esm INTERFACE ESM_HAVE_STB=1)
endif()

# Flags for our own executables (not forced on consumers of esm::esm).
add_library(esm_build_flags INTERFACE)
target_compile_options(esm_build_flags INTERFACE -Wall -Wextra)
if(ESM_NATIVE)
  target_compile_options(esm_build_flags INTERFACE -march=native)
endif()
if(CMAKE_BUILD_TYPE STREQUAL "Release")
  target_compile_options(esm_build_flags INTERFACE -O3)
endif()
if(ESM_SANITIZE)
  # Every UBSan check stops the program, except shift-exponent and
  # signed-integer-overflow, which are recoverable so that
  # tests/sanitizers/ubsan.supp can name the two known stb_image 2.27 cases;
  # halt_on_error=1 (the tests' UBSAN_OPTIONS, below) still stops at any
  # other report of either.
  target_compile_options(esm_build_flags INTERFACE -fsanitize=address,undefined -fno-omit-frame-pointer
                         -fno-sanitize-recover=all -fsanitize-recover=shift-exponent,signed-integer-overflow)
  target_link_options(esm_build_flags INTERFACE -fsanitize=address,undefined)
endif()

if(ESM_BUILD_EXAMPLES)
  file(GLOB _esm_examples CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/examples/*.cpp")
  foreach(src ${_esm_examples})
    get_filename_component(name ${src} NAME_WE)
    string(REPLACE "_" "-" exe ${name})
    add_executable(${exe} ${src})
    target_link_libraries(${exe} PRIVATE esm::esm esm_build_flags)
  endforeach()
endif()

if(ESM_BUILD_BENCH)
  file(GLOB _esm_bench CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/bench/*.cpp")
  foreach(src ${_esm_bench})
    get_filename_component(name ${src} NAME_WE)
    string(REPLACE "_" "-" exe ${name})
    add_executable(${exe} ${src})
    target_link_libraries(${exe} PRIVATE esm::esm esm_build_flags)
  endforeach()
endif()

if(ESM_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()

# ---------------------------------------------------------------------------
# Optional CUDA backend (kernels/cuda, static library esm::cuda): ON by
# default when a working CUDA compiler is found, and off (with a note)
# otherwise. The header-only CPU library never needs it. After the tools
# and tests (it links esm-depth/esm-bench and adds test_cuda_device), before
# the install rules (which export esm::cuda when it exists).
include(CheckLanguage)
if((NOT DEFINED ESM_CUDA OR ESM_CUDA) AND (NOT DEFINED CMAKE_CUDA_COMPILER OR EXISTS "${CMAKE_CUDA_COMPILER}"))
  check_language(CUDA)
endif()
set(_esm_have_cuda OFF)
if(CMAKE_CUDA_COMPILER AND EXISTS "${CMAKE_CUDA_COMPILER}")
  set(_esm_have_cuda ON)
endif()
option(ESM_CUDA "Build the CUDA backend (kernels/cuda -> esm::cuda)" ${_esm_have_cuda})
if(ESM_CUDA AND NOT _esm_have_cuda)
  message(STATUS "ESM_CUDA: no usable CUDA compiler (CMAKE_CUDA_COMPILER='${CMAKE_CUDA_COMPILER}'), backend disabled")
  set(ESM_CUDA OFF CACHE BOOL "Build the CUDA backend (kernels/cuda -> esm::cuda)" FORCE)
endif()
if(ESM_CUDA)
  if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
    set(CMAKE_CUDA_ARCHITECTURES "87;90")
  endif()
  enable_language(CUDA)
  add_subdirectory(kernels/cuda)
  message(STATUS "ESM_CUDA: CUDA backend on (architectures ${CMAKE_CUDA_ARCHITECTURES})")
  # `--device cuda` in the tools (examples/common/device.h); test_cli and
  # test_cuda_cli then expect the CUDA build's messages.
  foreach(_t esm-depth esm-bench test_cuda_cli)
    if(TARGET ${_t})
      target_link_libraries(${_t} PRIVATE esm::cuda)
      target_compile_definitions(${_t} PRIVATE ESM_HAVE_CUDA=1)
    endif()
  endforeach()
  # (test_cli's executable: a unity group's when ESM_TEST_UNITY, tests/CMakeLists.txt;
  # no other file of its group reads ESM_HAVE_CUDA)
  if(ESM_TEST_TARGET_test_cli AND TARGET ${ESM_TEST_TARGET_test_cli})
    target_compile_definitions(${ESM_TEST_TARGET_test_cli} PRIVATE ESM_HAVE_CUDA=1)
  endif()
endif()
# tests/test_cuda_cli.cpp runs the tools (with or without the backend).
foreach(_t esm-depth esm-bench)
  if(TARGET test_cuda_cli AND TARGET ${_t})
    add_dependencies(test_cuda_cli ${_t})
  endif()
endforeach()

# ---------------------------------------------------------------------------
# Install: headers, the tools that were built, an exported CMake package
# (find_package(esm) -> esm::esm, and esm::cuda when the CUDA backend is
# built) and a pkg-config file. Keep this block last: it reads the final
# properties of the targets above.
if(ESM_INSTALL)
  include(GNUInstallDirs)
  include(CMakePackageConfigHelpers)
  set(ESM_INSTALL_CMAKEDIR "${CMAKE_INSTALL_LIBDIR}/cmake/esm" CACHE STRING "Where esmConfig.cmake is installed")

  install(DIRECTORY include/esm DESTINATION "${CMAKE_INSTALL_INCLUDEDIR}")
  install(TARGETS esm EXPORT esmTargets)
  set(ESM_CONFIG_CUDA OFF)
  if(TARGET esm_cuda)  # the CUDA backend's library target (exported as esm::cuda)
    set(ESM_CONFIG_CUDA ON)
    set_target_properties(esm_cuda PROPERTIES EXPORT_NAME cuda)
    install(TARGETS esm_cuda EXPORT esmTargets
            ARCHIVE DESTINATION "${CMAKE_INSTALL_LIBDIR}" LIBRARY DESTINATION "${CMAKE_INSTALL_LIBDIR}")
  endif()
  foreach(_tool esm-depth esm-convert esm-eval esm-bench)
    if(TARGET ${_tool})
      # OPTIONAL: installing a partly built tree installs the tools that exist.
      install(TARGETS ${_tool} RUNTIME DESTINATION "${CMAKE_INSTALL_BINDIR}" OPTIONAL)
    endif()
  endforeach()
  install(EXPORT esmTargets NAMESPACE esm:: FILE esmTargets.cmake DESTINATION "${ESM_INSTALL_CMAKEDIR}")

  # What the package config must find again on the consumer's side.
  set(ESM_CONFIG_OPENMP OFF)
  if(OpenMP_CXX_FOUND)
    set(ESM_CONFIG_OPENMP ON)
  endif()
  set(ESM_CONFIG_XSIMD OFF)
  if(ESM_XSIMD_INCLUDE_DIR)
    set(ESM_CONFIG_XSIMD ON)
  endif()
  set(ESM_CONFIG_STB OFF)
  if(ESM_STB_INCLUDE_DIR)
    set(ESM_CONFIG_STB ON)
  endif()
  configure_package_config_file(cmake/esmConfig.cmake.in "${PROJECT_BINARY_DIR}/esmConfig.cmake"
                                INSTALL_DESTINATION "${ESM_INSTALL_CMAKEDIR}")
  if(ESM_CONFIG_CUDA)
    write_basic_package_version_file("${PROJECT_BINARY_DIR}/esmConfigVersion.cmake"
                                     VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
  else()  # header-only: any architecture
    write_basic_package_version_file("${PROJECT_BINARY_DIR}/esmConfigVersion.cmake"
                                     VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion ARCH_INDEPENDENT)
  endif()
  install(FILES "${PROJECT_BINARY_DIR}/esmConfig.cmake" "${PROJECT_BINARY_DIR}/esmConfigVersion.cmake"
          DESTINATION "${ESM_INSTALL_CMAKEDIR}")

  # pkg-config: paths relative to the .pc file, so `cmake --install --prefix X` works.
  set(_pcdir "${CMAKE_INSTALL_LIBDIR}/pkgconfig")
  if(IS_ABSOLUTE "${_pcdir}")
    set(ESM_PC_PREFIX "${CMAKE_INSTALL_PREFIX}")
  else()
    file(RELATIVE_PATH _up "/root/${_pcdir}" "/root")
    string(REGEX REPLACE "/$" "" _up "${_up}")
    set(ESM_PC_PREFIX "\${pcfiledir}/${_up}")
  endif()
  foreach(_d INCLUDEDIR LIBDIR)
    if(IS_ABSOLUTE "${CMAKE_INSTALL_${_d}}")
      set(ESM_PC_${_d} "${CMAKE_INSTALL_${_d}}")
    else()
      set(ESM_PC_${_d} "\${prefix}/${CMAKE_INSTALL_${_d}}")
    endif()
  endforeach()
  set(ESM_PC_CFLAGS "")
  set(ESM_PC_LIBS "")
  if(ESM_CONFIG_OPENMP)
    string(APPEND ESM_PC_CFLAGS " ${OpenMP_CXX_FLAGS}")
    string(APPEND ESM_PC_LIBS " ${OpenMP_CXX_FLAGS}")
  endif()
  if(ESM_CONFIG_XSIMD)
    string(APPEND ESM_PC_CFLAGS " -I${ESM_XSIMD_INCLUDE_DIR} -DESM_HAVE_XSIMD=1")
  endif()
  if(ESM_CONFIG_STB)
    string(APPEND ESM_PC_CFLAGS " -I${ESM_STB_INCLUDE_DIR} -DESM_HAVE_STB=1")
  endif()
  if(ESM_CONFIG_CUDA)
    get_target_property(_cuda_name esm_cuda OUTPUT_NAME)
    if(NOT _cuda_name)
      set(_cuda_name esm_cuda)
    endif()
    string(APPEND ESM_PC_CFLAGS " -DESM_HAVE_CUDA=1")
    string(APPEND ESM_PC_LIBS " -L\${libdir} -l${_cuda_name} -lcudart")
  endif()
  string(STRIP "${ESM_PC_CFLAGS}" ESM_PC_CFLAGS)
  string(STRIP "${ESM_PC_LIBS}" ESM_PC_LIBS)
  configure_file(cmake/esm.pc.in "${PROJECT_BINARY_DIR}/esm.pc" @ONLY)
  install(FILES "${PROJECT_BINARY_DIR}/esm.pc" DESTINATION "${_pcdir}")
endif()
