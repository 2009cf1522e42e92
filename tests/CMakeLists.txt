# Every tests/test_*.cpp is a CTest test of its own: one doctest executable
# per file, or per group of files (ESM_TEST_UNITY below).
find_path(ESM_DOCTEST_INCLUDE_DIR doctest/doctest.h REQUIRED)

add_library(esm_test_main STATIC main.cpp)
target_include_directories(esm_test_main PUBLIC ${ESM_DOCTEST_INCLUDE_DIR} ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(esm_test_main PUBLIC esm::esm esm_build_flags)
target_compile_definitions(esm_test_main PUBLIC
  ESM_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
  ESM_GOLDEN_DIR="${CMAKE_CURRENT_SOURCE_DIR}/golden"
  ESM_SHARED_DIR="${ESM_SHARED_DIR}"
  ESM_BINARY_DIR="${PROJECT_BINARY_DIR}")

file(GLOB _esm_tests CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp")

# Unity groups (ESM_TEST_UNITY, on by default). The library is header-only,
# so every test file used to compile the kernels it reaches once more: under
# ASan + UBSan a test file took ~4 minutes, nearly all of it in the library
# (measured: five operator test files in one unit compile in about the time
# of one of them alone). Grouped files are compiled into one executable per
# group, from one generated source that includes each file inside a
# namespace of its own (esm_unity_<file>), so their file-local helpers stay
# apart as in separate translation units; the headers they include are
# included first, at global scope, so that their own #include lines expand to
# nothing. A grouped file must therefore not #include anything conditionally.
# Every file stays its own CTest test: the group's executable runs with
# --source-file=*/<file>.cpp, and a run that selects no test case fails.
# Standalone (one executable each, as without unity): test_memory replaces
# the global operator new (in a group it would replace the allocator of the
# group's other tests too, hiding ASan's new/delete mismatch checks from them);
# test_cuda_cli includes the CUDA backend's header conditionally.
# (scripts/sanitize.sh --tsan builds test_concurrency alone: ESM_TEST_UNITY=OFF.)
# ESM_TEST_UNITY=OFF builds one executable per file (quicker to rebuild one).
option(ESM_TEST_UNITY "Compile the test files in a few unity groups (see tests/CMakeLists.txt)" ON)
set(_esm_standalone test_memory test_cuda_cli)
# ops: the operator tests (scripts/cross_arm64.sh runs this group under qemu);
# model: all the others, with the tests that run the tools (which are then
# built before it). Two groups, not three: a group's compile time is mostly
# the kernels it instantiates, not its test code (under ASan + UBSan the
# 3-file tools group took 674 s, the 12-file model group 635 s), so the
# tools' tests, once a group of their own, ride along with the model's.
set(_esm_group_ops test_core test_ops_conv test_ops_fast test_ops_fast_misc test_ops_misc)

function(esm_add_ctest name target)
  add_test(NAME ${name} COMMAND ${target} ${ARGN} WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
  set_tests_properties(${name} PROPERTIES TIMEOUT 1800)
  if(ESM_SANITIZE)
    # The tools the tests start inherit this too.
    set_tests_properties(${name} PROPERTIES ENVIRONMENT
      "UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1:suppressions=${CMAKE_CURRENT_SOURCE_DIR}/sanitizers/ubsan.supp")
  endif()
endfunction()

set(_esm_groups ops model)
foreach(g ${_esm_groups})
  set(_esm_members_${g})
endforeach()
foreach(src ${_esm_tests})
  get_filename_component(name ${src} NAME_WE)
  if(name IN_LIST _esm_group_ops)
    set(g ops)
  else()
    set(g model)
  endif()
  if(NOT ESM_TEST_UNITY OR name IN_LIST _esm_standalone)
    add_executable(${name} ${src})
    target_link_libraries(${name} PRIVATE esm_test_main)
    esm_add_ctest(${name} ${name})
    # the group as a label, unity or not (ctest -L ops: scripts/cross_arm64.sh)
    set_tests_properties(${name} PROPERTIES LABELS ${g})
    # the executable that holds this file's tests (CMakeLists.txt above uses it)
    set(ESM_TEST_TARGET_${name} ${name} PARENT_SCOPE)
    set(ESM_TEST_TARGET_${name} ${name})
    continue()
  endif()
  list(APPEND _esm_members_${g} ${src})
  esm_add_ctest(${name} tests_${g} "--source-file=*/${name}.cpp")
  set_tests_properties(${name} PROPERTIES FAIL_REGULAR_EXPRESSION "test cases: +0 [|]" LABELS ${g})
  set(ESM_TEST_TARGET_${name} tests_${g} PARENT_SCOPE)
  set(ESM_TEST_TARGET_${name} tests_${g})
endforeach()

foreach(g ${_esm_groups})
  if(NOT _esm_members_${g})
    continue()
  endif()
  # Headers first (each file's #include lines, in order of first appearance), then the files.
  set(_includes)
  set(_body)
  foreach(src ${_esm_members_${g}})
    get_filename_component(name ${src} NAME_WE)
    file(STRINGS ${src} _lines REGEX "^#include")
    foreach(l ${_lines})
      if(NOT l IN_LIST _includes)
        list(APPEND _includes "${l}")
      endif()
    endforeach()
    string(APPEND _body "namespace esm_unity_${name} {\n#include \"${src}\"\n}  // namespace esm_unity_${name}\n")
  endforeach()
  string(REPLACE ";" "\n" _head "${_includes}")
  set(_out "${CMAKE_CURRENT_BINARY_DIR}/unity/tests_${g}.cpp")
  # written only when its text changes (configure_file), so a re-configure rebuilds nothing
  file(WRITE "${_out}.in" "// Generated by tests/CMakeLists.txt (ESM_TEST_UNITY): the ${g} test group.\n${_head}\n\n${_body}")
  configure_file("${_out}.in" "${_out}" COPYONLY)
  add_executable(tests_${g} "${_out}")
  target_link_libraries(tests_${g} PRIVATE esm_test_main)
  # rebuilt when a member file changes (it is #included, which CMake's scanner sees too)
  set_source_files_properties("${_out}" PROPERTIES OBJECT_DEPENDS "${_esm_members_${g}}")
endforeach()

# test_cli runs the tools as subprocesses (from ESM_BINARY_DIR): build them first.
if(TARGET ${ESM_TEST_TARGET_test_cli} AND ESM_BUILD_EXAMPLES AND TARGET esm-depth)
  add_dependencies(${ESM_TEST_TARGET_test_cli} esm-depth esm-convert esm-eval)
  target_compile_definitions(${ESM_TEST_TARGET_test_cli} PRIVATE ESM_TEST_TOOLS=1)
endif()

# test_hostile runs the tools on hostile input too (it skips those not built).
if(TARGET ${ESM_TEST_TARGET_test_hostile} AND ESM_BUILD_EXAMPLES AND TARGET esm-depth)
  add_dependencies(${ESM_TEST_TARGET_test_hostile} esm-depth esm-convert esm-eval)
endif()

# test_eval runs esm-eval as a subprocess (it skips those checks when the tool is not built).
if(TARGET ${ESM_TEST_TARGET_test_eval} AND ESM_BUILD_EXAMPLES AND TARGET esm-eval)
  add_dependencies(${ESM_TEST_TARGET_test_eval} esm-eval)
endif()

# Packaging: install into a temporary prefix and build examples/consumer with find_package(esm).
if(ESM_INSTALL)
  add_test(NAME install_consumer
           COMMAND ${CMAKE_COMMAND} "-DESM_BUILD_DIR=${PROJECT_BINARY_DIR}" "-DESM_SOURCE_DIR=${PROJECT_SOURCE_DIR}"
                   "-DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/install_consumer" "-DCXX=${CMAKE_CXX_COMPILER}"
                   "-DGENERATOR=${CMAKE_GENERATOR}" -P "${CMAKE_CURRENT_SOURCE_DIR}/install_consumer.cmake")
  set_tests_properties(install_consumer PROPERTIES TIMEOUT 600)
endif()
