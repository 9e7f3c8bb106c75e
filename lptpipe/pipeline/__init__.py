"""The stage runner: DAG, fingerprints, manifests, locks, executors.

Import from the modules; this package re-exports nothing.

  stage.py       Stage (name, version, run, upstream, params section, inputs) and StageContext
  graph.py       StageGraph: the explicit ordered stage list, validated; from/only selection
  params.py      load_stage_defaults() from manifests/stages.toml, apply_overrides(["stage.param=value"])
  fingerprint.py sha256 fingerprints; DigestCache (raw-input content digests, memoised per file)
  plan.py        plan_scene(): the fingerprint, parameters and raw inputs of every stage of a scene
  manifest.py    <work>/<scene>/manifest.json (statuses running / done / failed), atomic writes
  run_config.py  <work>/run.json: save_run_config / load_run_config, for resume
  lock.py        SceneLock: one fcntl.flock per scene work dir, non-blocking
  parquet_io.py  RowGroupWriter / RowGroupReader: one row group per triplet, strict schemas, fixed bytes
  scene.py       run_scene(): one scene's stages in this process, under its lock
  pool.py        worker processes for jobs > 1 (a dead worker fails only its scene)
  runner.py      run_pipeline(): the entry point; returns a RunResult (result.py) with summary()
  status.py      work_status(): scenes x stages (done, stale, failed, missing, running, interrupted, unreadable)

A stage author writes (stages/project.py):

    SCHEMA = pa.schema([("row", pa.int16()), ("col", pa.int16()), ("kept", pa.bool_())])

    def run(ctx: StageContext) -> None:
        with RowGroupReader(ctx.upstream_path("accumulate"), accumulate.SCHEMA) as points, \\
                RowGroupWriter(ctx.output, SCHEMA) as out:
            for group in ctx.progress(points.iter_row_groups(), total=points.num_row_groups, desc="project"):
                row, col, kept = project_points(column_numpy(group, "xyz"), **ctx.params)
                out.write({"row": row, "col": col, "kept": kept})

    STAGE = Stage("project", version="1", run=run, upstream=("accumulate",), params="project")

A stage that reads raw files (scans, tables, a checkpoint) also gives `inputs`, a module-level
function (scene, params, resources) -> list of paths; their contents enter its fingerprint, and
ctx.raw_inputs hands the same list to run(). With jobs > 1, stage functions and resources are pickled.

The CLI author writes (lptpipe/commands/run.py):

    params = apply_overrides(load_stage_defaults(), overrides)
    save_run_config(work, {"dataroot": dataroot, "version": version, "overrides": overrides, "scenes": scenes})
    result = run_pipeline(STAGES, scenes, work, params, resources=resources, jobs=jobs,
                          from_stage=from_stage, only_stage=only_stage)
    typer.echo(result.summary(), err=True)
    raise typer.Exit(0 if result.ok else 1)

and `resume` rebuilds the same call from load_run_config(work); `status` prints
work_status(work, scenes, STAGES, params, resources).render().
"""
