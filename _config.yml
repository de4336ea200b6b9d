title: "ZNSAC-BC, reproduced"
author: "the znsac project"
copyright: "2026"
only_build_toc_files: true
exclude_patterns: [_build, .venv, tests, "**.ipynb_checkpoints", benchmarks, data, runs]
execute:
  execute_notebooks: cache
  timeout: 1800
  exclude_patterns: []
sphinx:
  extra_extensions:
    - sphinx.ext.autodoc
    - sphinx.ext.napoleon
    - sphinx.ext.viewcode
  config:
    html_show_copyright: false
    autodoc_member_order: bysource
    autodoc_typehints: none
    autodoc_inherit_docstrings: false
    suppress_warnings: ["mystnb.unknown_mime_type"]
    nb_merge_streams: true
html:
  use_repository_button: false
  use_issues_button: false
launch_buttons:
  notebook_interface: classic
  binderhub_url: ""
  colab_url: ""
  thebe: false
