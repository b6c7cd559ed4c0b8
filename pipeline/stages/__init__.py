"""One module per stage (or family of stages). Each exposes ``COMMANDS: dict[str, callable]``,
typer-annotated functions that read params, call ``lada`` and write the outs declared in dvc.yaml.
Modules import ``lada`` inside the command bodies so that ``lada --help`` stays fast."""
