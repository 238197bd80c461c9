//! Each command: its clap arguments converted into the library's request, the call, and the
//! report a person reads on stderr (or the data a script reads on stdout).

use landing_sites::cluster::{self, PlanRequest};
use landing_sites::detect::{detect, Accept, DetectArgs, Report, Summary};
use landing_sites::engine::progress::Mode;
use landing_sites::engine::workdir::with_free_space;
use landing_sites::synth::{generate, Landscape, SynthParams};
use landing_sites::{Connectivity, DsmGaps, Error, Order, Params, Quadtree, Threads};

use super::{
    AcceptArg, Command, ConnArg, DetectCli, DsmGapsArg, EvalCli, LandscapeArg, MethodArg,
    MethodCli, OrderArg, PlanCli, SynthCli,
};

/// Runs one parsed command.
pub fn dispatch(command: Command) -> Result<(), Error> {
    match command {
        Command::Completions { shell } => {
            let mut cmd = <super::Cli as clap::CommandFactory>::command();
            clap_complete::generate(shell, &mut cmd, "landing-sites", &mut std::io::stdout());
            Ok(())
        }
        Command::Man => {
            let cmd = <super::Cli as clap::CommandFactory>::command();
            clap_mangen::Man::new(cmd)
                .render(&mut std::io::stdout())
                .map_err(|e| Error::io("writing the manual page", e))
        }
        Command::Detect(c) => run_detect(*c),
        Command::Nearest(c) => run_nearest(c),
        Command::Synth(c) => run_synth(c),
        Command::Eval(c) => run_eval(c),
        Command::Plan(c) => run_plan(*c),
        Command::Pass1(c) => {
            let (reused, computed) = cluster::pass1(&c.state, c.shard, Mode::detect(c.quiet))
                .map_err(|e| with_free_space(e, &[&c.state]))?;
            if !c.quiet {
                eprintln!(
                    "shard {}: {computed} tiles computed, {reused} already done",
                    c.shard
                );
            }
            Ok(())
        }
        Command::Stitch(c) => {
            let stitched =
                cluster::stitch(&c.state).map_err(|e| with_free_space(e, &[&c.state]))?;
            for w in &stitched.findings.warnings {
                eprintln!("warning: {w}");
            }
            eprintln!("stitched: {} landing zones", stitched.zones);
            Ok(())
        }
        Command::Classify(c) => cluster::classify(&c.state, c.shard, Mode::detect(c.quiet))
            .map(|_| ())
            .map_err(|e| with_free_space(e, &[&c.state])),
        Command::Publish(c) => {
            // (The COG and the products are made beside --out.)
            let beside = c.out.parent().filter(|p| !p.as_os_str().is_empty());
            let written = [beside.unwrap_or(std::path::Path::new(".")), &c.state];
            let warnings = cluster::publish(&c.state, &c.out, Mode::detect(c.quiet))
                .map_err(|e| with_free_space(e, &written))?;
            for w in warnings.iter().filter(|_| !c.quiet) {
                eprintln!("warning: {w}");
            }
            Ok(())
        }
        Command::Slurm(c) => {
            let mut sbatch: Vec<String> = [
                ("partition", &c.partition),
                ("time", &c.time),
                ("mem", &c.mem),
                ("account", &c.account),
            ]
            .into_iter()
            .filter_map(|(k, v)| v.as_ref().map(|v| format!("--{k}={v}")))
            .collect();
            sbatch.extend(c.sbatch_arg.iter().cloned());
            let (out, ids) = cluster::slurm(&c.state, c.out.as_deref(), &sbatch, c.submit)?;
            eprintln!(
                "wrote {}/slurm/{{pass1,stitch,classify,publish}}.sbatch; publish writes {}",
                c.state.display(),
                out.display()
            );
            for (step, id) in ["pass1", "stitch", "classify", "publish"].iter().zip(ids) {
                println!("{step} {id}");
            }
            Ok(())
        }
    }
}

impl MethodCli {
    /// The method and its thresholds, validated by the library.
    fn params(&self) -> Result<Params, Error> {
        let connectivity = match self.connectivity {
            ConnArg::Eight => Connectivity::Eight,
            ConnArg::Four => Connectivity::Four,
        };
        let order = match self.order {
            OrderArg::Strict => Order::Strict,
            OrderArg::Paper => Order::Paper,
        };
        let params = Params::new(
            self.max_slope,
            self.object_height,
            self.min_area,
            connectivity,
            order,
        )?
        .with_dsm_gaps(match self.dsm_gaps {
            DsmGapsArg::NoSurface => DsmGaps::NoSurface,
            DsmGapsArg::Ground => DsmGaps::Ground,
        });
        if self.method != MethodArg::Quadtree {
            return Ok(params);
        }
        Ok(params.with_quadtree(Quadtree {
            max_variance_m2: self.max_variance,
            min_block: self.min_block,
            max_block: self.max_block,
            merge_tolerance_m: self.merge_tolerance,
        })?)
    }
}

fn run_detect(c: DetectCli) -> Result<(), Error> {
    let pairs: Vec<(String, String)> = c
        .config
        .chunks_exact(2)
        .map(|kv| (kv[0].clone(), kv[1].clone()))
        .collect();
    landing_sites::detect::set_config(&pairs)?;
    let args = DetectArgs {
        params: c.method.params()?,
        threads: match c.threads {
            Some(n) => Threads::new(n)?,
            None => Threads::all_cores(),
        },
        dsm: c.dsm,
        dtm: c.dtm,
        out: c.out,
        tile_size: c.tile_size,
        summary: c.outputs.summary,
        preview: c.outputs.preview,
        progress: Mode::detect(c.quiet),
        state: c.state,
        min_radius: c.outputs.min_radius,
        zones: c.outputs.zones,
        exclude: c.outputs.exclude,
        exclude_buffer: c.outputs.exclude_buffer,
        creation_options: c.outputs.co,
        assign_srs: c.a_srs,
        accept: accepted(&c.accept),
    };
    let report = detect(&args)?;
    if !c.quiet {
        eprintln!("{}", final_line(&args, &report));
    }
    Ok(())
}

/// The line `detect` ends with.
fn final_line(args: &DetectArgs, report: &Report) -> String {
    let s: &Summary = match report {
        Report::UpToDate { .. } => {
            return format!(
                "{}: up to date — no input tile and no parameter changed since the run recorded in the state",
                args.out.display()
            )
        }
        Report::Ran(s) => s,
    };
    let reuse = if args.state.is_some() {
        format!(
            ", {} tiles reused, {} computed",
            s.tiles_reused, s.tiles_computed
        )
    } else {
        String::new()
    };
    let valid = (s.pixels - s.class_pixels.nodata).max(1) as f64;
    format!(
        "{}: {} landing zones, {:.0} m² of landing ground ({:.1} % of valid pixels), {:.1} s{reuse}",
        args.out.display(),
        s.landing_zones,
        s.landing_area_m2,
        100.0 * s.class_pixels.landing as f64 / valid,
        s.seconds.total
    )
}

fn run_plan(c: PlanCli) -> Result<(), Error> {
    let p = cluster::plan(&PlanRequest {
        dsm: &c.dsm,
        dtm: &c.dtm,
        dir: &c.state,
        shards: c.shards,
        params: c.method.params()?,
        tile_size: c.tile_size,
        threads: Threads::new(c.threads)?,
        out: c.out.as_deref(),
        quiet: c.quiet,
        accept: &accepted(&c.accept),
        outputs: cluster::PlanOutputs {
            summary: c.outputs.summary,
            preview: c.outputs.preview,
            min_radius_m: c.outputs.min_radius,
            zones: c.outputs.zones,
            exclude: c.outputs.exclude,
            exclude_buffer_m: c.outputs.exclude_buffer,
            creation_options: c.outputs.co,
            assign_srs: c.a_srs,
        },
    })
    // (The state folder may be the plan's to make: its parent's disk then.)
    .map_err(|e| {
        let parent = c.state.parent().filter(|p| !p.as_os_str().is_empty());
        with_free_space(e, &[&c.state, parent.unwrap_or(std::path::Path::new("."))])
    })?;
    if !c.quiet {
        eprintln!(
            "planned {}×{} px in {} shards in {}",
            p.width,
            p.height,
            p.shards,
            c.state.display()
        );
    }
    Ok(())
}

fn run_synth(c: SynthCli) -> Result<(), Error> {
    let p = SynthParams {
        width: c.size[0],
        height: c.size[1],
        res: c.res,
        seed: c.seed,
        landscape: match c.landscape {
            LandscapeArg::Rolling => Landscape::Rolling,
            LandscapeArg::Mountain => Landscape::Mountain,
            LandscapeArg::Urban => Landscape::Urban,
        },
        max_slope_deg: c.max_slope,
        min_area_m2: c.min_area,
        object_height_m: c.object_height,
        truth: true,
    };
    p.validate(c.tiles)?;
    use landing_sites::engine::progress::{Pass, Unit};
    let pass = Pass::start(Mode::detect(false), "synth", 2, Unit::Steps);
    pass.step(&format!("generating {} × {} px", p.width, p.height));
    let scene = generate(&p);
    pass.inc(1);
    pass.step(&format!("writing {}", c.out.display()));
    let files = landing_sites::scene::write_scene(&scene, &c.out, c.tiles)?;
    pass.inc(1);
    pass.finish();
    println!(
        "{}",
        serde_json::to_string_pretty(&files).expect("serialisable")
    );
    Ok(())
}

fn run_eval(c: EvalCli) -> Result<(), Error> {
    let s = landing_sites::eval::score::evaluate_files(&c.pred, &c.truth)?;
    if c.json {
        println!("{}", serde_json::to_string(&s).expect("serialisable"));
        return Ok(());
    }
    println!(
        "precision {:.4}  recall {:.4}  F1 {:.4}  IoU {:.4}",
        s.precision, s.recall, s.f1, s.iou
    );
    println!(
        "TP {}  FP {}  FN {}  over {} pixels valid in both",
        s.true_positives, s.false_positives, s.false_negatives, s.valid_pixels
    );
    println!("confusion (rows truth 0-5, columns prediction 0-5):");
    for row in &s.confusion.matrix {
        let cells: Vec<String> = row.iter().map(|n| format!("{n:>12}")).collect();
        println!("  {}", cells.join(" "));
    }
    Ok(())
}

fn run_nearest(c: super::NearestCli) -> Result<(), Error> {
    use landing_sites::io::nearest::{Query, ZonesIndex};
    for (v, what) in [
        (c.min_radius, "--min-radius"),
        (c.min_area, "--min-area"),
        (c.max_distance, "--max-distance"),
    ] {
        if let Some(v) = v.filter(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(Error::Input(format!(
                "{what} must be a finite number of at least 0, got {v}"
            )));
        }
    }
    if c.k == 0 {
        return Err(Error::Input("-k must be at least 1".into()));
    }
    let index = ZonesIndex::open(&c.zones)?;
    let (x, y) = match (c.at, c.lonlat) {
        (Some(p), _) => p,
        (None, Some((lon, lat))) => {
            if !(-180.0..=180.0).contains(&lon) || !(-90.0..=90.0).contains(&lat) {
                return Err(Error::Input(format!(
                    "--lonlat {lon},{lat}: longitude must be in [-180, 180], latitude in [-90, 90]"
                )));
            }
            index.from_lonlat(lon, lat)?
        }
        (None, None) => unreachable!("clap requires a position"),
    };
    let hits = index.nearest(&Query {
        x,
        y,
        k: c.k,
        min_radius_m: c.min_radius,
        min_area_m2: c.min_area,
        max_distance_m: c.max_distance,
    })?;
    let text = match c.format {
        super::NearestFormat::Geojson => {
            let doc = landing_sites::io::nearest::feature_collection(&hits);
            serde_json::to_string_pretty(&doc).expect("JSON serialises")
        }
        super::NearestFormat::Text => landing_sites::io::nearest::text(&hits),
    };
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{text}").map_err(|e| Error::io("writing to standard output", e))
}

/// The input checks `--accept` names, as the library's.
fn accepted(args: &[AcceptArg]) -> Vec<Accept> {
    args.iter()
        .map(|a| match a {
            AcceptArg::SwappedModels => Accept::SwappedModels,
            AcceptArg::IdenticalModels => Accept::IdenticalModels,
            AcceptArg::OverlappingTiles => Accept::OverlappingTiles,
            AcceptArg::OneSidedCrs => Accept::OneSidedCrs,
            AcceptArg::SkippedTiles => Accept::SkippedTiles,
        })
        .collect()
}
