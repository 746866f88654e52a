# The eProsima Fast DDS peer of the endfuser node (tests/interop/test_fastdds.py). The message types are generated
# by fastddsgen from idl/ at build time, one call per IDL folder so that the generated headers keep the
# `<pkg>/msg/dds_/<Type>_.h` paths that their own #includes use.
#   cmake -S tests/interop/fastdds -B target/fastdds_peer && cmake --build target/fastdds_peer
cmake_minimum_required(VERSION 3.16)
project(endfuser_fastdds_peer CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(fastcdr REQUIRED)
find_package(fastrtps REQUIRED)
find_program(FASTDDSGEN fastddsgen REQUIRED)

set(IDL_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/idl)
set(GEN ${CMAKE_BINARY_DIR}/gen)
file(GLOB_RECURSE IDL_FILES RELATIVE ${IDL_ROOT} CONFIGURE_DEPENDS ${IDL_ROOT}/*.idl)
list(TRANSFORM IDL_FILES PREPEND ${IDL_ROOT}/ OUTPUT_VARIABLE IDL_ABS)

set(IDL_DIRS)
foreach(rel ${IDL_FILES})
  get_filename_component(dir ${rel} DIRECTORY)
  list(APPEND IDL_DIRS ${dir})
endforeach()
list(REMOVE_DUPLICATES IDL_DIRS)

set(GEN_SOURCES)
foreach(dir ${IDL_DIRS})
  file(GLOB files CONFIGURE_DEPENDS ${IDL_ROOT}/${dir}/*.idl)
  set(outs)
  foreach(f ${files})
    get_filename_component(stem ${f} NAME_WE)
    list(APPEND outs ${GEN}/${dir}/${stem}.cxx ${GEN}/${dir}/${stem}.h
                     ${GEN}/${dir}/${stem}PubSubTypes.cxx ${GEN}/${dir}/${stem}PubSubTypes.h)
  endforeach()
  # -cs: case-sensitive identifiers, as ROS names need (PointStamped_ has a member point_ beside the type Point_).
  # Every IDL as a dependency: an included type's change regenerates its users too.
  add_custom_command(
    OUTPUT ${outs}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${GEN}/${dir}
    COMMAND ${FASTDDSGEN} -replace -cs -I ${IDL_ROOT} -d ${GEN}/${dir} -t ${CMAKE_BINARY_DIR}/fastddsgen_tmp ${files}
    DEPENDS ${IDL_ABS}
    COMMENT "fastddsgen ${dir}"
    VERBATIM)
  list(APPEND GEN_SOURCES ${outs})
endforeach()
file(MAKE_DIRECTORY ${CMAKE_BINARY_DIR}/fastddsgen_tmp)

add_executable(fastdds_peer peer.cpp ${GEN_SOURCES})
target_include_directories(fastdds_peer PRIVATE ${GEN})
target_compile_options(fastdds_peer PRIVATE -Wall -Wno-unused-variable)
target_link_libraries(fastdds_peer PRIVATE fastrtps fastcdr pthread)
