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
endforeach()
