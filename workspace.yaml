load_from:
  - python_module:
      module_name: assets.definitions
      attribute: defs
      working_directory: .
