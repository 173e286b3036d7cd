//! `swslam calibrate`: the experiment's noise parameters fitted to the residuals at the
//! true states ([`crate::calibrate`]), printed as TOML to paste into the experiment.

use super::{ExperimentArgs, SetArgs};
use crate::error::{Error, Result};

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    #[command(flatten)]
    set: SetArgs,
    /// Fit each σ on the residuals inside the 99.9 % χ² gate of the previous fit, corrected
    /// for the truncation: real data's gross outliers then do not inflate it.
    #[arg(long)]
    robust: bool,
}

pub fn calibrate(args: CalibrateArgs) -> Result<()> {
    let path = &args.experiment.experiment;
    let mut e = args.experiment.load_with(&args.set)?;
    let (source, _) = crate::runner::load_source(&mut e, false)?;
    let config = e.config.clone();
    let mut reload = |sigma_v: f64, sigma_omega: f64| -> Result<crate::step::Source> {
        let mut c = config.clone();
        let Some(d) = c.dataset.as_mut() else {
            return Err(Error::Usage("only a dataset is reloaded".into()));
        };
        d.sigma_v = sigma_v;
        d.sigma_omega = sigma_omega;
        let d = d.clone();
        Ok(crate::dataset::source::load(&c, &d, false)?.source)
    };
    let calibration = crate::calibrate::calibrate(&e.config, &source, args.robust, &mut reload)?;
    let what = match &e.config.dataset {
        Some(d) => format!("{:?} robot {}", d.kind, d.robot).to_lowercase(),
        None => format!("simulation, seed {}", e.config.seed),
    };
    println!(
        "# swslam calibrate {}{}{}: maximum-likelihood noise at the true states ({what}, {} steps{})",
        path.display(),
        if args.set.set.is_empty() { "" } else { " --set " },
        args.set.set.join(" --set "),
        source.steps.len(),
        if args.robust {
            "; robust: residuals outside the 99.9 % gate left out"
        } else {
            ""
        }
    );
    print!("{}", calibration.toml());
    Ok(())
}
