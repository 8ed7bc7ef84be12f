load_from:
  - python_module:
      module_name: keepoff_dagster.definitions
      working_directory: .
      location_name: keepoff
