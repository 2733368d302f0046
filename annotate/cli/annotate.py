"""``realad annotate`` and ``realad prompts`` (registered by :mod:`annotate.cli.main`)."""
from __future__ import annotations

import json
from dataclasses import asdict

import typer

import prompts as prompt_registry
from annotate import engine
from annotate.backends import BackendOptions
from annotate.backends.openai import ServedOptions
from annotate.cli.common import READ_ANNO_OPTION, SOURCE_OPTION, SPLIT_OPTION, VERSION_OPTION, cli_errors
from annotate.cli.fields import field_help, option
from annotate.config import AnnotateConfig, AnnotateError, BackendStopped, RayOptions, parse_part
from annotate.replay import contacts, replay_config

# `realad annotate`'s defaults and help texts come from the config dataclasses (annotate/cli/fields.py).
_C, _B, _S, _R = AnnotateConfig, BackendOptions, ServedOptions, RayOptions

#: Each flag of `realad annotate` -> the config field it sets ("<option dict>.<key>" for the option
#: dicts); a replay (--from-run) overrides exactly the fields of the flags given.
ANNOTATE_FIELDS = {
    "root": "root", "source": "source", "model": "model", "store_dir": "store", "backend": "backend",
    "command_mode": "command_mode", "strategy_prompt": "strategy_prompt", "command_prompt": "command_prompt",
    "prompt_dir": "prompt_dirs", "encoder": "encoder", "max_attempts": "max_attempts", "seed": "seed",
    "batch_size": "batch_size", "limit": "limit", "part": "part", "frames_per_shard": "frames_per_shard",
    "resume": "resume", "retry_errors": "retry_errors", "skip_bad": "skip_bad", "image_workers": "image_workers",
    "max_image_pixels": "max_image_pixels", "image_policy": "image_policy", "trust_remote_code": "trust_remote_code",
    "executor": "executor",
    "version": "source_options.version", "split": "source_options.split", "read_anno": "source_options.read_anno",
    **{name: f"backend_options.{name}" for name in
       ("device", "dtype", "attn_implementation", "max_pixels", "max_new_tokens", "temperature", "top_p")},
    "server": "backend_options.servers",
    **{name: f"backend_options.{name}" for name in
       ("api_key_env", "concurrency", "request_timeout", "max_retries", "server_kind", "server_down_after",
        "max_answer_bytes")},
    "ray_address": "executor_options.address",
    **{name: f"executor_options.{name}" for name in
       ("workers", "gpus_per_worker", "cpus_per_worker", "frames_per_task")},
}
_SERVED_ONLY = {n for n, f in ANNOTATE_FIELDS.items() if f.partition(".")[2] in _S.__dataclass_fields__
                and f.partition(".")[2] not in _B.__dataclass_fields__}


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether flag ``name`` was set on the command line or by an environment variable (not its default)."""
    # by name: typer vendors its own click (typer._click), whose ParameterSource is not click's
    source = ctx.get_parameter_source(name)
    return getattr(source, "name", None) in ("COMMANDLINE", "ENVIRONMENT")


def _field_values(params: dict) -> dict:
    """Config field ("<dict>.<key>" for option dicts) -> the value its flag gives."""
    values = {field: params[name] for name, field in ANNOTATE_FIELDS.items()}
    values["part"] = parse_part(params["part"]) if params["part"] else None
    values["prompt_dirs"] = tuple(params["prompt_dir"] or ())
    values["backend_options.servers"] = tuple(params["server"] or ())
    values["source_options.read_anno"] = params["read_anno"] or None
    return values


def _fresh_config(ctx: typer.Context, params: dict) -> dict:
    """AnnotateConfig keyword arguments of a run without --from-run."""
    for name, flag in (("root", "ROOT"), ("store_dir", "--store"), ("source", "--source")):
        if params[name] is None:
            raise AnnotateError(f"{flag} is required (or --from-run STORE/runs/<run_id>.json to replay a run)")
    values = _field_values(params)
    served = params["backend"] == "openai"
    if not served:
        given = sorted("--" + n.replace("_", "-") for n in _SERVED_ONLY if _given(ctx, n))
        if given:
            raise AnnotateError(f"{', '.join(given)}: for --backend openai (a served model), "
                                f"not --backend {params['backend']}")
    cfg: dict = {"source_options": {}, "backend_options": {}, "executor_options": {}}
    for name, field in ANNOTATE_FIELDS.items():
        head, _, key = field.partition(".")
        value = values[field]
        if not key:
            cfg[head] = value
        elif head == "backend_options" and (served or name not in _SERVED_ONLY):
            cfg[head][key] = value
        elif head == "source_options" and value is not None:
            cfg[head][key] = value
        elif head == "executor_options" and (params["executor"] == "ray" or _given(ctx, name)) and value is not None:
            cfg[head][key] = value
    if params["executor"] == "local" and "address" in cfg["executor_options"]:
        cfg["executor_options"]["ray_address"] = cfg["executor_options"].pop("address")  # named as the flag
    return cfg


def prompts_cmd(
    prompt_dir: list[str] | None = typer.Option(None, "--prompt-dir", help="Extra folder of NAME.txt prompts."),
    show: str | None = typer.Option(None, "--show", help="Print the full text of this prompt id."),
) -> None:
    """List the prompts that can be selected by id, with their sha256."""
    with cli_errors():
        if show:
            p = prompt_registry.load_prompt(show, prompt_dir or ())
            typer.echo(p.text)
            return
        for p in prompt_registry.list_prompts(prompt_dir or ()).values():
            typer.echo(json.dumps({"id": p.id, "sha256": p.sha256, "path": str(p.path)}))


def annotate_cmd(
    ctx: typer.Context,
    root: str | None = typer.Argument(None, help=field_help(_C, "root")),
    from_run: str | None = typer.Option(None, "--from-run", help="Replay the run recorded in STORE/runs/<run_id>.json "
                                           "with exactly its configuration; flags given beside it override those fields "
                                           "(the new run's record lists them). API keys are never recorded: set the "
                                           "variable --api-key-env names."),
    source: str | None = typer.Option(None, "--source", "-s", help=SOURCE_OPTION.help),
    model: str | None = option(_C, "model", "--model", "-m", default=None),
    store_dir: str | None = option(_C, "store", "--store", default=None),
    backend: str = option(_C, "backend", "--backend", "-b"),
    server: list[str] | None = option(_S, "servers", "--server"),
    api_key_env: str | None = option(_S, "api_key_env", "--api-key-env"),
    concurrency: int = option(_S, "concurrency", "--concurrency"),
    request_timeout: float = option(_S, "request_timeout", "--request-timeout"),
    max_retries: int = option(_S, "max_retries", "--max-retries"),
    server_kind: str | None = option(_S, "server_kind", "--server-kind"),
    server_down_after: float = option(_S, "server_down_after", "--server-down-after"),
    max_answer_bytes: int = option(_S, "max_answer_bytes", "--max-answer-bytes"),
    command_mode: str = option(_C, "command_mode", "--command-mode"),
    strategy_prompt: str = option(_C, "strategy_prompt", "--strategy-prompt"),
    command_prompt: str | None = option(_C, "command_prompt", "--command-prompt"),
    prompt_dir: list[str] | None = option(_C, "prompt_dirs", "--prompt-dir"),
    encoder: str = option(_C, "encoder", "--encoder"),
    max_attempts: int = option(_C, "max_attempts", "--max-attempts"),
    seed: int = option(_C, "seed", "--seed"),
    batch_size: int = option(_C, "batch_size", "--batch-size"),
    limit: int | None = option(_C, "limit", "--limit"),
    part: str | None = option(_C, "part", "--part", "--shard"),
    frames_per_shard: int = option(_C, "frames_per_shard", "--frames-per-shard"),
    resume: bool = option(_C, "resume", "--resume/--no-resume"),
    retry_errors: bool = option(_C, "retry_errors", "--retry-errors"),
    version: str | None = VERSION_OPTION,
    split: str | None = SPLIT_OPTION,
    read_anno: bool = READ_ANNO_OPTION,
    skip_bad: bool = option(_C, "skip_bad", "--skip-bad"),
    device: str = option(_B, "device", "--device"),
    dtype: str = option(_B, "dtype", "--dtype"),
    attn_implementation: str | None = option(_B, "attn_implementation", "--attn-implementation"),
    max_pixels: int | None = option(_B, "max_pixels", "--max-pixels"),
    max_new_tokens: int = option(_B, "max_new_tokens", "--max-new-tokens"),
    temperature: float = option(_B, "temperature", "--temperature"),
    top_p: float = option(_B, "top_p", "--top-p"),
    image_workers: int = option(_C, "image_workers", "--image-workers"),
    max_image_pixels: int = option(_C, "max_image_pixels", "--max-image-pixels"),
    image_policy: str = option(_C, "image_policy", "--image-policy"),
    trust_remote_code: bool = option(_C, "trust_remote_code", "--trust-remote-code"),
    strict: bool = typer.Option(False, "--strict", help="Exit 1 if any frame stayed invalid or had a data error."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    json_summary: bool = typer.Option(False, "--json", help="Print the closing summary as JSON."),
    executor: str = option(_C, "executor", "--executor"),
    ray_address: str | None = option(_R, "address", "--ray-address"),
    workers: int | None = option(_R, "workers", "--workers"),
    gpus_per_worker: float | None = option(_R, "gpus_per_worker", "--gpus-per-worker"),
    cpus_per_worker: float = option(_R, "cpus_per_worker", "--cpus-per-worker"),
    frames_per_task: int | None = option(_R, "frames_per_task", "--frames-per-task"),
) -> None:
    """Annotate the front frames of a dataset with driving strategies and commands, into a store.

    --part i/N (alias --shard) annotates one machine's part of the keys; a store shard is one of its Parquet files.
    """
    params = {name: value for name, value in ctx.params.items()}
    with cli_errors():
        if from_run:
            values = _field_values(params)
            overrides = {field: values[field] for name, field in ANNOTATE_FIELDS.items() if _given(ctx, name)}
            cfg, provenance = replay_config(from_run, overrides, progress=not quiet)
            reach = contacts(cfg, provenance["overrides"])
            if reach:  # someone else's record may name any server: say where this machine's data go
                typer.echo(f"replaying run {provenance['replayed_from']}: {reach}", err=True)
        else:
            cfg, provenance = AnnotateConfig(**_fresh_config(ctx, params), progress=not quiet), None
        try:
            summary = engine.run_annotate(cfg, provenance=provenance)  # looked up here: tests replace it
        except BackendStopped as exc:  # started, then every server went down: finished frames are committed
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
    if json_summary:
        typer.echo(json.dumps(asdict(summary), default=str))
    else:
        typer.echo(summary.to_text())
    if summary.processed and summary.unanswered == summary.processed:  # not one answer stored
        typer.echo(f"error: none of the {summary.processed} frames could be annotated (see the `error` column, "
                   f"e.g. `realad stats {cfg.store}`)", err=True)
        raise typer.Exit(1)
    if strict and not summary.ok:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``realad prompts`` and ``realad annotate`` to the ``realad`` app."""
    app.command("prompts")(prompts_cmd)
    app.command("annotate")(annotate_cmd)
