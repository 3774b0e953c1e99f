//! The progress bar of long commands: one style, hidden under `NTR_QUIET=1` (and, by
//! indicatif, when stderr is not a terminal).

/// A bar over `len` units of `what`, or a spinner counting them when `len` is unknown.
pub fn bar(len: Option<u64>, what: &str) -> indicatif::ProgressBar {
    if std::env::var("NTR_QUIET").is_ok_and(|v| v != "0") {
        return indicatif::ProgressBar::hidden();
    }
    let (b, template) = match len {
        Some(n) => (
            indicatif::ProgressBar::new(n),
            format!("{what} {{pos}}/{{len}} [{{bar:30}}] {{elapsed_precise}} ETA {{eta_precise}} {{msg}}"),
        ),
        None => (
            indicatif::ProgressBar::new_spinner(),
            format!("{{spinner}} {what} {{pos}} {{elapsed_precise}} {{msg}}"),
        ),
    };
    b.set_style(
        indicatif::ProgressStyle::with_template(&template)
            .expect("template")
            .progress_chars("=> "),
    );
    b
}
