# One doctest executable per tests/test_*.cpp, each a CTest test.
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
foreach(src ${_esm_tests})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE esm_test_main)
  add_test(NAME ${name} COMMAND ${name} WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
  set_tests_properties(${name} PROPERTIES TIMEOUT 1800)
  if(ESM_SANITIZE)
    # The tools the tests start inherit this too.
    set_tests_properties(${name} PROPERTIES ENVIRONMENT
      "UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1:suppressions=${CMAKE_CURRENT_SOURCE_DIR}/sanitizers/ubsan.supp")
  endif()
endforeach()

# test_cli runs the tools as subprocesses (from ESM_BINARY_DIR): build them first.
if(TARGET test_cli AND ESM_BUILD_EXAMPLES AND TARGET esm-depth)
  add_dependencies(test_cli esm-depth esm-convert esm-eval)
  target_compile_definitions(test_cli PRIVATE ESM_TEST_TOOLS=1)
endif()

# test_hostile runs the tools on hostile input too (it skips those not built).
if(TARGET test_hostile AND ESM_BUILD_EXAMPLES AND TARGET esm-depth)
  add_dependencies(test_hostile esm-depth esm-convert esm-eval)
endif()

# test_eval runs esm-eval as a subprocess (it skips those checks when the tool is not built).
if(TARGET test_eval AND ESM_BUILD_EXAMPLES AND TARGET esm-eval)
  add_dependencies(test_eval esm-eval)
endif()

# Packaging: install into a temporary prefix and build examples/consumer with find_package(esm).
if(ESM_INSTALL)
  add_test(NAME install_consumer
           COMMAND ${CMAKE_COMMAND} "-DESM_BUILD_DIR=${PROJECT_BINARY_DIR}" "-DESM_SOURCE_DIR=${PROJECT_SOURCE_DIR}"
                   "-DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/install_consumer" "-DCXX=${CMAKE_CXX_COMPILER}"
                   "-DGENERATOR=${CMAKE_GENERATOR}" -P "${CMAKE_CURRENT_SOURCE_DIR}/install_consumer.cmake")
  set_tests_properties(install_consumer PROPERTIES TIMEOUT 600)
endif()
