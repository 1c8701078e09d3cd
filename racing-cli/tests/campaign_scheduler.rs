//! The campaign's scale-out under real schedulers: the tiny campaign of
//! `tests/fixtures/campaign-tiny/` (six runs: four conditioned, two fixed-TWR references) is
//! trained three ways, each on a fresh copy of the fixture in a temporary folder:
//!
//! - in one process (`campaign run`), the reference;
//! - as a SLURM job array of four shards (`racing/campaigns/slurm/campaign-array.sbatch`,
//!   `sbatch --wait --array=0-3`) on a one-node cluster on localhost that the test starts
//!   (slurmctld, slurmd and, where it starts, a private munged) and always stops;
//! - as GNU parallel jobs, one run each
//!   (`campaign status --pending | parallel -j 2 campaign run --only {}`).
//!
//! Each way must give the same `campaign report`. REPORT.md is compared byte for byte, without
//! normalizing: it holds lap times, scores and run names but no wall-clock, machine or commit
//! (those are only in `summary.json`), and `report` runs in the copy's folder with the relative
//! `--manifest manifest.toml`, so its "Built by" line is the same too. Since the tiny policies
//! all crash, the report's tables say little; each run's `eval.csv` (speeds, flight times,
//! heading errors of every evaluated point) is compared byte for byte as well. Every worker
//! trains on one thread (`RAYON_NUM_THREADS=1`; the sbatch script derives it from
//! `--cpus-per-task=1`). Each run's `summary.json` records the command that finished it: the
//! test checks that the scheduler's shard or job did, not some other call.
//!
//! A scheduler that is not installed (`sbatch`, `slurmctld`, `slurmd`; `parallel`), not running
//! as root (slurmd must be), or a cluster that does not come up skips its test with a message
//! (it passes); `.ci/run` installs Debian's `slurm-wlm`, `munge` and `parallel`. Nothing leaves
//! the loopback interface.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use racing_cli::campaign::{Manifest, RunStatus, RunSummary};

const CAMPAIGN: &str = env!("CARGO_BIN_EXE_campaign");
const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/campaign-tiny");
const SBATCH_SCRIPT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../racing/campaigns/slurm/campaign-array.sbatch"
);
/// Runs in the fixture manifest.
const RUNS: usize = 6;
/// Array tasks of the SLURM job (so two shards get two runs and two get one).
const SHARDS: usize = 4;
/// Bound on a whole campaign under a scheduler (they take seconds).
const CAMPAIGN_TIMEOUT: Duration = Duration::from_secs(120);

/// A fresh copy of the fixture campaign (manifest and base config) in a temporary folder: its
/// `runs/` and `results/` land there.
fn campaign_copy() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    for f in ["manifest.toml", "tiny.toml"] {
        std::fs::copy(Path::new(FIXTURE).join(f), d.path().join(f)).unwrap();
    }
    d
}

/// `campaign` in the campaign folder `dir`, training on one thread.
fn campaign(dir: &Path) -> Command {
    let mut c = Command::new(CAMPAIGN);
    c.current_dir(dir).env("RAYON_NUM_THREADS", "1");
    c
}

fn run_ok(c: &mut Command, what: &str) -> Output {
    let out = c.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Waits for `child` at most `limit`; kills it and returns `None` past that.
fn wait_bounded(child: &mut Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return Some(s);
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// What a finished campaign leaves that must not depend on how it was scheduled.
#[derive(Debug)]
struct Outcome {
    /// `results/REPORT.md` as `campaign report` wrote it.
    report: String,
    /// Each run's `eval.csv`, by `study/name`.
    evals: BTreeMap<String, String>,
    /// The command recorded in each run's `summary.json`, by `study/name`, in manifest order.
    commands: Vec<(String, String)>,
}

/// Checks that every run of the campaign in `dir` is done, runs `campaign report` there and
/// collects the [`Outcome`].
fn outcome(dir: &Path) -> Outcome {
    let m = Manifest::from_file(&dir.join("manifest.toml")).unwrap();
    assert_eq!(m.runs.len(), RUNS);
    for r in &m.runs {
        assert_eq!(m.status(r), RunStatus::Done, "{}", r.id());
    }
    run_ok(
        campaign(dir).args(["report", "--manifest", "manifest.toml"]),
        "campaign report",
    );
    let report = std::fs::read_to_string(m.results_dir.join("REPORT.md")).unwrap();
    let mut evals = BTreeMap::new();
    let mut commands = Vec::new();
    for r in &m.runs {
        let d = m.result_dir(r);
        evals.insert(r.id(), std::fs::read_to_string(d.join("eval.csv")).unwrap());
        let s: RunSummary =
            serde_json::from_str(&std::fs::read_to_string(d.join("summary.json")).unwrap())
                .unwrap();
        commands.push((r.id(), s.command));
    }
    Outcome {
        report,
        evals,
        commands,
    }
}

/// The one-process campaign, trained once for all tests of this file.
fn reference() -> &'static Outcome {
    static REF: OnceLock<Outcome> = OnceLock::new();
    REF.get_or_init(|| {
        let d = campaign_copy();
        let t0 = Instant::now();
        run_ok(
            campaign(d.path()).args(["run", "--manifest", "manifest.toml"]),
            "one-process campaign run",
        );
        let o = outcome(d.path());
        eprintln!("one-process campaign: {:.1} s", t0.elapsed().as_secs_f64());
        o
    })
}

fn assert_same_as_reference(got: &Outcome, how: &str) {
    let want = reference();
    assert_eq!(
        got.report, want.report,
        "the report of the campaign {how} differs from the one-process report"
    );
    assert_eq!(got.evals.len(), want.evals.len());
    for (id, csv) in &want.evals {
        assert_eq!(
            got.evals.get(id),
            Some(csv),
            "{id}: eval.csv of the campaign {how} differs from the one-process run's"
        );
    }
}

/// `name` on the PATH, or in the sbin folders (slurmctld, slurmd and munged live there and a
/// non-login PATH may lack them).
fn which(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/usr/local/sbin", "/sbin"].map(PathBuf::from))
        .map(|d| d.join(name))
        .find(|p| {
            use std::os::unix::fs::PermissionsExt;
            p.metadata()
                .is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
        })
}

#[test]
fn one_process_campaign_finishes_and_reports_every_run() {
    let r = reference();
    for needle in [
        "### Study `tiny`",
        "| 2.00 |",
        "| 3.50 |",
        "| film*-c 16/32 | 2 |",
        "| naive-c 16/32 | 2 |",
    ] {
        assert!(r.report.contains(needle), "no `{needle}` in:\n{}", r.report);
    }
    assert!(!r.report.contains("Not finished yet"), "{}", r.report);
    assert!(!r.report.contains("Stale"), "{}", r.report);
    assert_eq!(r.evals.len(), RUNS);
    for (id, cmd) in &r.commands {
        assert!(
            cmd.contains(" run --manifest manifest.toml") && !cmd.contains("--shard"),
            "{id}: {cmd}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// SLURM

/// The SLURM programs the test needs.
struct Slurm {
    sbatch: PathBuf,
    sinfo: PathBuf,
    scancel: PathBuf,
    slurmctld: PathBuf,
    slurmd: PathBuf,
}

impl Slurm {
    fn find() -> Result<Self, String> {
        let get = |n: &str| which(n).ok_or_else(|| format!("no `{n}`"));
        Ok(Self {
            sbatch: get("sbatch")?,
            sinfo: get("sinfo")?,
            scancel: get("scancel")?,
            slurmctld: get("slurmctld")?,
            slurmd: get("slurmd")?,
        })
    }
}

fn free_loopback_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn cpus() -> usize {
    Command::new("nproc")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

/// The last lines of a log file, for messages.
fn tail(p: &Path, lines: usize) -> String {
    let t = std::fs::read_to_string(p).unwrap_or_default();
    let v: Vec<&str> = t.lines().collect();
    format!(
        "--- {} ---\n{}\n",
        p.display(),
        v[v.len().saturating_sub(lines)..].join("\n")
    )
}

/// A one-node SLURM cluster on localhost in a temporary folder: its daemons are stopped (and
/// its jobs cancelled) when it is dropped, also when the test fails.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
    scancel: PathBuf,
    /// Started daemons, in start order.
    daemons: Vec<(&'static str, Child)>,
}

impl Cluster {
    fn path(&self, f: &str) -> PathBuf {
        self.dir.path().join(f)
    }

    /// A client command (`sbatch`, `sinfo`, ...) talking to this cluster.
    fn client(&self, program: &Path) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn spawn(&mut self, name: &'static str, program: &Path, args: &[&str]) -> Result<(), String> {
        let log = |ext: &str| File::create(self.path(&format!("{name}.{ext}"))).unwrap();
        let child = Command::new(program)
            .args(args)
            .env("SLURM_CONF", &self.conf)
            .stdin(Stdio::null())
            .stdout(log("out"))
            .stderr(log("err"))
            .spawn()
            .map_err(|e| format!("starting {}: {e}", program.display()))?;
        self.daemons.push((name, child));
        Ok(())
    }

    /// Whether every daemon still runs; the first that ended, with its log, otherwise.
    fn check_alive(&mut self) -> Result<(), String> {
        for (name, c) in &mut self.daemons {
            if let Ok(Some(s)) = c.try_wait() {
                return Err(format!("{name} exited ({s})"));
            }
        }
        Ok(())
    }

    fn logs(&self) -> String {
        [
            "slurmctld.log",
            "slurmd.log",
            "slurmctld.err",
            "slurmd.err",
            "munged.err",
        ]
        .iter()
        .map(|f| self.path(f))
        .filter(|p| p.exists())
        .map(|p| tail(&p, 15))
        .collect()
    }

    /// Starts munged (if it starts; else the cluster uses auth/none), slurmctld and slurmd,
    /// and waits until the node is idle.
    fn start(slurm: &Slurm) -> Result<Self, String> {
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let mut c = Cluster {
            conf: dir.path().join("slurm.conf"),
            dir,
            scancel: slurm.scancel.clone(),
            daemons: Vec::new(),
        };
        for d in ["state", "spool"] {
            std::fs::create_dir(c.path(d)).map_err(|e| e.to_string())?;
        }
        let auth = match c.start_munged() {
            Ok(socket) => format!(
                "AuthType=auth/munge\nCredType=cred/munge\nAuthInfo=socket={}\n",
                socket.display()
            ),
            Err(why) => {
                eprintln!("slurm test: munged did not start ({why}); using auth/none");
                "AuthType=auth/none\nCredType=cred/none\n".into()
            }
        };
        let p = |f: &str| c.path(f).display().to_string();
        let conf = format!(
            "ClusterName=ucnc-test\n\
             SlurmctldHost=localhost\n\
             SlurmctldPort={ctld_port}\n\
             SlurmdPort={d_port}\n\
             SlurmUser=root\n\
             SlurmdUser=root\n\
             {auth}\
             StateSaveLocation={state}\n\
             SlurmdSpoolDir={spool}\n\
             SlurmctldPidFile={ctld_pid}\n\
             SlurmdPidFile={d_pid}\n\
             SlurmctldLogFile={ctld_log}\n\
             SlurmdLogFile={d_log}\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             AccountingStorageType=accounting_storage/none\n\
             JobCompType=jobcomp/none\n\
             MpiDefault=none\n\
             MailProg=/bin/true\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_CPU\n\
             ReturnToService=2\n\
             NodeName=localhost NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN\n\
             PartitionName=test Nodes=localhost Default=YES MaxTime=INFINITE State=UP\n",
            ctld_port = free_loopback_port(),
            d_port = free_loopback_port(),
            state = p("state"),
            spool = p("spool"),
            ctld_pid = p("slurmctld.pid"),
            d_pid = p("slurmd.pid"),
            ctld_log = p("slurmctld.log"),
            d_log = p("slurmd.log"),
            cpus = cpus(),
        );
        std::fs::write(&c.conf, conf).map_err(|e| e.to_string())?;
        let conf = c.conf.display().to_string();
        // -D: in the foreground, so that the test owns the processes; -c: no saved state
        c.spawn(
            "slurmctld",
            &slurm.slurmctld,
            &["-D", "-c", "-i", "-f", &conf],
        )?;
        c.spawn(
            "slurmd",
            &slurm.slurmd,
            &["-D", "-N", "localhost", "-f", &conf],
        )?;
        let t0 = Instant::now();
        loop {
            c.check_alive()
                .map_err(|why| format!("{why}\n{}", c.logs()))?;
            let out = c
                .client(&slurm.sinfo)
                .args(["-h", "-N", "-o", "%N %t"])
                .output()
                .map_err(|e| e.to_string())?;
            let states = String::from_utf8_lossy(&out.stdout).to_string();
            if states.lines().any(|l| l.trim() == "localhost idle") {
                return Ok(c);
            }
            if t0.elapsed() > Duration::from_secs(60) {
                return Err(format!(
                    "the node is not idle after 60 s (sinfo: `{}` {})\n{}",
                    states.trim(),
                    String::from_utf8_lossy(&out.stderr).trim(),
                    c.logs()
                ));
            }
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// A munged of the cluster's own (key, socket, pid and seed files in its folder), so the
    /// host's munge setup is neither needed nor touched. Returns its socket.
    fn start_munged(&mut self) -> Result<PathBuf, String> {
        use std::os::unix::fs::PermissionsExt;
        let munged = which("munged").ok_or("no `munged`")?;
        let key = self.path("munge.key");
        let mut bytes = vec![0u8; 1024];
        std::io::Read::read_exact(
            &mut File::open("/dev/urandom").map_err(|e| e.to_string())?,
            &mut bytes,
        )
        .map_err(|e| e.to_string())?;
        std::fs::write(&key, bytes).map_err(|e| e.to_string())?;
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600))
            .map_err(|e| e.to_string())?;
        let socket = self.path("munge.socket");
        let arg = |k: &str, f: &str| format!("--{k}={}", self.path(f).display());
        let args = [
            "-F".to_string(),
            "--force".into(),
            arg("key-file", "munge.key"),
            arg("socket", "munge.socket"),
            arg("pid-file", "munged.pid"),
            arg("log-file", "munged.log"),
            arg("seed-file", "munged.seed"),
        ];
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        self.spawn("munged", &munged, &args)?;
        let t0 = Instant::now();
        while !socket.exists() {
            if let Err(why) = self.check_alive() {
                self.daemons.retain(|(n, _)| *n != "munged");
                return Err(format!("{why}: {}", tail(&self.path("munged.err"), 5)));
            }
            if t0.elapsed() > Duration::from_secs(10) {
                self.stop("munged");
                return Err("no socket after 10 s".into());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(socket)
    }

    /// Stops one daemon: SIGTERM, then SIGKILL after 10 s.
    fn stop(&mut self, name: &str) {
        let Some(i) = self.daemons.iter().position(|(n, _)| *n == name) else {
            return;
        };
        let (_, mut child) = self.daemons.remove(i);
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
        if wait_bounded(&mut child, Duration::from_secs(10)).is_none() {
            eprintln!("slurm test: {name} did not stop on SIGTERM; killed");
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if self.daemons.iter().any(|(n, _)| *n == "slurmctld") {
            // whatever is still queued or running (a failed or timed-out test)
            if let Ok(mut c) = self
                .client(&self.scancel.clone())
                .args(["--user", "root"])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
            {
                wait_bounded(&mut c, Duration::from_secs(10));
            }
        }
        for name in ["slurmd", "slurmctld", "munged"] {
            self.stop(name);
        }
    }
}

#[test]
fn a_slurm_array_of_shards_reports_like_one_process() {
    let slurm = match Slurm::find() {
        Ok(s) => s,
        Err(why) => {
            eprintln!(
                "SKIPPED slurm array test: {why} (`apt-get install slurm-wlm munge`; .ci/run does)"
            );
            return;
        }
    };
    if !is_root() {
        eprintln!("SKIPPED slurm array test: slurmd of the test cluster must run as root");
        return;
    }
    let t0 = Instant::now();
    let cluster = match Cluster::start(&slurm) {
        Ok(c) => c,
        Err(why) => {
            eprintln!("SKIPPED slurm array test: the test cluster did not start: {why}");
            return;
        }
    };
    eprintln!(
        "slurm test: one-node cluster up in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let d = campaign_copy();
    let t1 = Instant::now();
    let mut sbatch = cluster
        .client(&slurm.sbatch)
        .current_dir(d.path())
        .env("CAMPAIGN_MANIFEST", d.path().join("manifest.toml"))
        .env("CAMPAIGN_BIN", CAMPAIGN)
        // the script sets it from --cpus-per-task
        .env_remove("RAYON_NUM_THREADS")
        .arg("--wait")
        .arg(format!("--array=0-{}", SHARDS - 1))
        .arg("--cpus-per-task=1")
        .arg(format!("--output={}/slurm-%A_%a.out", d.path().display()))
        .arg(SBATCH_SCRIPT)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(File::create(d.path().join("sbatch.err")).unwrap())
        .spawn()
        .expect("start sbatch");
    let status = wait_bounded(&mut sbatch, CAMPAIGN_TIMEOUT);
    let mut job_logs: Vec<PathBuf> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("slurm-"))
        })
        .collect();
    job_logs.sort();
    let logs = || {
        let jobs: String = job_logs.iter().map(|p| tail(p, 20)).collect();
        let sbatch = tail(&d.path().join("sbatch.err"), 10);
        format!("{sbatch}{jobs}{}", cluster.logs())
    };
    match status {
        None => panic!(
            "the job array did not finish in {} s\n{}",
            CAMPAIGN_TIMEOUT.as_secs(),
            logs()
        ),
        Some(s) => assert!(s.success(), "sbatch --wait: {s}\n{}", logs()),
    }
    eprintln!(
        "slurm test: {SHARDS} array tasks done in {:.1} s",
        t1.elapsed().as_secs_f64()
    );
    assert_eq!(
        job_logs.len(),
        SHARDS,
        "one output per array task: {job_logs:?}"
    );
    let got = outcome(d.path());
    // run k of the manifest (0-based) is shard k % SHARDS + 1's
    for (k, (id, cmd)) in got.commands.iter().enumerate() {
        let shard = format!("--shard {}/{SHARDS}", k % SHARDS + 1);
        assert!(
            cmd.ends_with(&shard),
            "{id} was finished by `{cmd}`, not {shard}"
        );
    }
    assert_same_as_reference(&got, "as a SLURM job array");
    drop(cluster);
    eprintln!("slurm test: {:.1} s in all", t0.elapsed().as_secs_f64());
}

// ---------------------------------------------------------------------------------------------
// GNU parallel

#[test]
fn gnu_parallel_jobs_of_one_run_each_report_like_one_process() {
    let Some(parallel) = which("parallel") else {
        eprintln!(
            "SKIPPED GNU parallel test: no `parallel` (`apt-get install parallel`; .ci/run does)"
        );
        return;
    };
    let d = campaign_copy();
    let pending = run_ok(
        campaign(d.path()).args(["status", "--manifest", "manifest.toml", "--pending"]),
        "campaign status --pending",
    );
    assert_eq!(
        String::from_utf8_lossy(&pending.stdout).lines().count(),
        RUNS
    );
    let t0 = Instant::now();
    // -q keeps each argument whole (a binary path with spaces); {} is one `study/name`
    let log = d.path().join("parallel.log");
    let log_file = File::create(&log).unwrap();
    let mut job = Command::new("bash")
        .current_dir(d.path())
        .env("RAYON_NUM_THREADS", "1")
        .env("CAMPAIGN", CAMPAIGN)
        .env("PARALLEL_BIN", &parallel)
        .args([
            "-c",
            "set -o pipefail; \"$CAMPAIGN\" status --manifest manifest.toml --pending | \
             \"$PARALLEL_BIN\" --will-cite -q -j 2 \"$CAMPAIGN\" run --manifest manifest.toml \
             --only {}",
        ])
        .stdin(Stdio::null())
        .stdout(log_file.try_clone().unwrap())
        .stderr(log_file)
        .spawn()
        .expect("start bash");
    let status = wait_bounded(&mut job, CAMPAIGN_TIMEOUT);
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    match status {
        None => panic!(
            "parallel did not finish in {} s:\n{text}",
            CAMPAIGN_TIMEOUT.as_secs()
        ),
        Some(s) => assert!(s.success(), "parallel: {s}\n{text}"),
    }
    eprintln!(
        "parallel test: {RUNS} jobs done in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let got = outcome(d.path());
    for (id, cmd) in &got.commands {
        assert!(
            cmd.ends_with(&format!("--only {id}")),
            "{id} was finished by `{cmd}`, not by its own job"
        );
    }
    assert_same_as_reference(&got, "as GNU parallel jobs");
}
