//! Parameter-count reports: element counts grouped by top-level module (`encoder`, `input`,
//! `blocks`, `feat`, `tcn`, `lstm`, `norm`, `head`), for logs and the paper comparison.

use crate::policy::Policy;

/// `(module, elements)` per top-level module in registration order, then `("total", n)`.
pub fn param_report(policy: &dyn Policy) -> Vec<(String, usize)> {
    let mut out: Vec<(String, usize)> = Vec::new();
    let mut total = 0;
    for (_, p) in policy.params().iter() {
        let module = p.name.split('.').next().unwrap_or("").to_string();
        let n = p.value.numel();
        total += n;
        match out.iter_mut().find(|(m, _)| *m == module) {
            Some(e) => e.1 += n,
            None => out.push((module, n)),
        }
    }
    out.push(("total".into(), total));
    out
}

/// The report as aligned text lines (`module  count  (x.xxM)`).
pub fn format_param_report(policy: &dyn Policy) -> String {
    let mut s = format!("{} parameters:\n", policy.config().arch.name());
    for (m, n) in param_report(policy) {
        s.push_str(&format!("  {m:<10} {n:>11}  ({:.2}M)\n", n as f64 / 1e6));
    }
    s
}
