title: "ZNSAC-BC, reproduced"
author: "the znsac project"
copyright: "2026"
only_build_toc_files: true
exclude_patterns: [_build, .venv, tests, "**.ipynb_checkpoints", benchmarks, data, runs, README.md]
execute:
  # Every build executes every notebook from its default parameters: they read the committed run
  # records (data/results), so a cache keyed on the notebooks' code would go stale when records change.
  # Training, when a page needs a smoke set, is cached by the run records themselves (_build/smoke).
  execute_notebooks: force
  timeout: 1800
  allow_errors: false
  exclude_patterns: []
parse:
  myst_enable_extensions: [dollarmath, amsmath, colon_fence, deflist]
sphinx:
  extra_extensions:
    - sphinx.ext.autodoc
    - sphinx.ext.napoleon
    - sphinx.ext.viewcode
    - znsac.book          # MathJax from the local npm package when make book installed it
  config:
    html_show_copyright: false
    autodoc_member_order: bysource
    autodoc_typehints: none
    autodoc_inherit_docstrings: false
    suppress_warnings: ["mystnb.unknown_mime_type"]
    nb_merge_streams: true
    nb_execution_show_tb: true
    # -n checks every cross-reference. Offline there is no intersphinx, so references to outside
    # classes (numpy, pathlib, torch, ...) cannot resolve; napoleon also reads a "Returns:" line of
    # prose ("One row per cell: ...") as a type. Both are ignored; every other broken reference fails.
    nitpick_ignore_regex:
      - [py:class, '.*\s.*']
      - [py:class, '(numpy|np|pathlib|collections\.abc|torch|nn|pandas|pd|typing|os|h5py|gym|gymnasium|argparse|dataclasses)\..*']
      - [py:class, '(Tensor|Path|Any|Callable|Sequence|Iterable|Mapping|NamedTuple|Generator|Coefficient|Config|RunRecord|TrainingData|Batch|ActFn)']
      - [py:class, 'NOTES']   # napoleon reads znsac.sweep.GROUP_SIZE's "(NOTES: ...)" comment as a type
      - [py:exc, '(ConfigError|DataError|RunError|ZnsacError)']
html:
  use_repository_button: false
  use_issues_button: false
launch_buttons:
  notebook_interface: classic
  binderhub_url: ""
  colab_url: ""
  thebe: false
