# Passed as CMAKE_PROJECT_INCLUDE by launch_scripts/setup_ros.sh when it builds msg/<pkg> against the ROS 2 wheels
# from PyPI. The wheels' `<pkg>::<pkg>__rosidl_generator_py` export targets (std_msgs, builtin_interfaces, ...) name
# the include directories of the machine that built them (/opt/python/cp311-cp311/include/python3.11 and its numpy),
# which do not exist here, and CMake refuses to generate a target that links them. Before generation (a deferred
# call, when every find_package has run), point those entries at this Python's and numpy's include directories
# (ENDFUSER_PYTHON_INCLUDE_DIR / ENDFUSER_NUMPY_INCLUDE_DIR, from the venv python): the files pip installed stay as
# they are, and a colcon build against a real ROS 2 install never includes this.
if(NOT ENDFUSER_PYTHON_INCLUDE_DIR OR NOT ENDFUSER_NUMPY_INCLUDE_DIR)
  message(FATAL_ERROR "ros_wheel_exports.cmake needs -DENDFUSER_PYTHON_INCLUDE_DIR and -DENDFUSER_NUMPY_INCLUDE_DIR")
endif()

function(_endfuser_fix_wheel_include_dirs)
  get_directory_property(targets DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}" IMPORTED_TARGETS)
  foreach(t IN LISTS targets)
    get_target_property(dirs ${t} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT dirs OR NOT "${dirs}" MATCHES "/opt/python/")
      continue()
    endif()
    list(TRANSFORM dirs REPLACE "^/opt/python/[^/]+/include/python[0-9.]+$" "${ENDFUSER_PYTHON_INCLUDE_DIR}")
    list(TRANSFORM dirs REPLACE "^/opt/python/[^/]+/lib/python[0-9.]+/site-packages/numpy/.*$" "${ENDFUSER_NUMPY_INCLUDE_DIR}")
    if("${dirs}" MATCHES "/opt/python/")
      message(FATAL_ERROR "${t}: an include directory of the wheel builder this file does not know how to map: ${dirs}")
    endif()
    set_target_properties(${t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${dirs}")
  endforeach()
endfunction()
cmake_language(DEFER CALL _endfuser_fix_wheel_include_dirs)
