//! Golden tests: one trial per fixture found in the repository's fixture folder and in every
//! folder of `$STRATA_GOLDEN_DIR`, each failing with the report lines of its failed outputs.

use libtest_mimic::{Arguments, Failed, Trial};
use strata_golden::{discover, env_fixture_dirs, repo_fixture_dir, run_fixture, Status};

fn main() {
    let args = Arguments::from_args();
    let mut dirs = vec![repo_fixture_dir().expect("run inside the checkout")];
    dirs.extend(env_fixture_dirs());
    let found = discover(&dirs).expect("fixture folders must be readable");
    let repo = repo_fixture_dir()
        .expect("run inside the checkout")
        .canonicalize()
        .expect("repository fixture folder");
    let mut trials: Vec<Trial> = found
        .into_iter()
        .map(|f| {
            // Fixtures from $STRATA_GOLDEN_DIR carry their folder so names stay unique.
            let name = if f.dir == repo {
                format!("golden::{}", f.name)
            } else {
                format!("golden::{}::{}", f.dir.display(), f.name)
            };
            Trial::test(name, move || {
                let lines = run_fixture(&f);
                for l in &lines {
                    println!("{l}");
                }
                let failed: Vec<String> = lines
                    .iter()
                    .filter(|l| l.status == Status::Fail)
                    .map(|l| l.to_string())
                    .collect();
                if failed.is_empty() {
                    Ok(())
                } else {
                    Err(Failed::from(failed.join("\n")))
                }
            })
        })
        .collect();
    // The repository's own fixtures must be there: an empty discovery must not pass.
    trials.push(Trial::test("golden::repo_fixtures_present", || {
        let repo = repo_fixture_dir().map_err(|e| Failed::from(e.to_string()))?;
        let found = discover(&[repo]).map_err(|e| Failed::from(e.to_string()))?;
        for want in [
            "vggt_tiny",
            "vggt_518",
            "pi0_tiny",
            "ga_tiny",
            "router_tiny",
            "dhash_tiny",
        ] {
            if !found.iter().any(|f| f.name == want) {
                return Err(format!("repository fixture {want} not discovered").into());
            }
        }
        Ok(())
    }));
    libtest_mimic::run(&args, trials).exit();
}
