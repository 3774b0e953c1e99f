//! Compile-time unrolling for WGSL. llvmpipe does not unroll loops, so register tiles written
//! as loops over private arrays end up in memory and run ~100x slower. Kernels instead write
//!
//! ```text
//! //@for i in 0..TM
//!     var acc{i}: vec4<f32>;
//! //@end
//! ```
//!
//! and the host expands the block once per value, substituting `{expr}` (integer arithmetic
//! over loop variables and defines: + - * / % and parentheses). `//@if EXPR` ... `//@end`
//! keeps its block only when EXPR is non-zero (layout variants without runtime branches).
//! Blocks nest.
use std::collections::HashMap;

pub fn expand(source: &str, defines: &[(&str, u32)]) -> Result<String, String> {
    let vars: HashMap<String, i64> = defines
        .iter()
        .map(|(k, v)| (k.to_string(), *v as i64))
        .collect();
    let lines: Vec<&str> = source.lines().collect();
    let mut out = String::with_capacity(source.len() * 2);
    expand_lines(&lines, &vars, &mut out)?;
    Ok(out)
}

fn expand_lines(
    lines: &[&str],
    vars: &HashMap<String, i64>,
    out: &mut String,
) -> Result<(), String> {
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        if let Some(cond) = line.trim().strip_prefix("//@if ") {
            let end = matching_end(lines, i)?;
            if eval(cond.trim(), vars)? != 0 {
                expand_lines(&lines[i + 1..end], vars, out)?;
            }
            i = end + 1;
        } else if let Some(head) = line.trim().strip_prefix("//@for ") {
            let end = matching_end(lines, i)?;
            let (var, range) = head
                .split_once(" in ")
                .ok_or_else(|| format!("unroll: bad loop header `{head}`"))?;
            let (lo, hi) = range
                .split_once("..")
                .ok_or_else(|| format!("unroll: bad range `{range}`"))?;
            let (lo, hi) = (eval(lo.trim(), vars)?, eval(hi.trim(), vars)?);
            for v in lo..hi {
                let mut inner = vars.clone();
                inner.insert(var.trim().to_string(), v);
                expand_lines(&lines[i + 1..end], &inner, out)?;
            }
            i = end + 1;
        } else {
            out.push_str(&substitute(line, vars)?);
            out.push('\n');
            i += 1;
        }
    }
    Ok(())
}

fn matching_end(lines: &[&str], start: usize) -> Result<usize, String> {
    let mut depth = 0;
    for (j, l) in lines.iter().enumerate().skip(start) {
        let t = l.trim();
        if t.starts_with("//@for ") || t.starts_with("//@if ") {
            depth += 1;
        } else if t == "//@end" {
            depth -= 1;
            if depth == 0 {
                return Ok(j);
            }
        }
    }
    Err(format!("unroll: `{}` has no //@end", lines[start].trim()))
}

/// Replace `{expr}` by its value where every identifier in expr is a known variable;
/// other braces (WGSL blocks) are left alone.
fn substitute(line: &str, vars: &HashMap<String, i64>) -> Result<String, String> {
    if vars.is_empty() || !line.contains('{') {
        return Ok(line.to_string());
    }
    let mut out = String::with_capacity(line.len());
    let mut rest = line;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        match after.find('}') {
            Some(close) if is_expr(&after[..close], vars) => {
                out.push_str(&eval(&after[..close], vars)?.to_string());
                rest = &after[close + 1..];
            }
            _ => {
                out.push('{');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    Ok(out)
}

fn is_expr(s: &str, vars: &HashMap<String, i64>) -> bool {
    !s.trim().is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "_+-*/%() ".contains(c))
        && s.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .filter(|w| !w.is_empty() && !w.chars().all(|c| c.is_ascii_digit()))
            .all(|w| vars.contains_key(w))
}

/// Integer expression: + - * / % with the usual precedence, parentheses, variables.
fn eval(s: &str, vars: &HashMap<String, i64>) -> Result<i64, String> {
    let tokens: Vec<String> = tokenize(s);
    let mut pos = 0;
    let v = sum(&tokens, &mut pos, vars)?;
    if pos != tokens.len() {
        return Err(format!("unroll: cannot evaluate `{s}`"));
    }
    Ok(v)
}

fn tokenize(s: &str) -> Vec<String> {
    let mut t = Vec::new();
    let mut cur = String::new();
    for c in s.chars() {
        if c.is_ascii_alphanumeric() || c == '_' {
            cur.push(c);
        } else {
            if !cur.is_empty() {
                t.push(std::mem::take(&mut cur));
            }
            if !c.is_whitespace() {
                t.push(c.to_string());
            }
        }
    }
    if !cur.is_empty() {
        t.push(cur);
    }
    t
}

fn sum(t: &[String], pos: &mut usize, vars: &HashMap<String, i64>) -> Result<i64, String> {
    let mut v = product(t, pos, vars)?;
    while *pos < t.len() && (t[*pos] == "+" || t[*pos] == "-") {
        let op = t[*pos].clone();
        *pos += 1;
        let r = product(t, pos, vars)?;
        v = if op == "+" { v + r } else { v - r };
    }
    Ok(v)
}

fn product(t: &[String], pos: &mut usize, vars: &HashMap<String, i64>) -> Result<i64, String> {
    let mut v = atom(t, pos, vars)?;
    while *pos < t.len() && ["*", "/", "%"].contains(&t[*pos].as_str()) {
        let op = t[*pos].clone();
        *pos += 1;
        let r = atom(t, pos, vars)?;
        v = match op.as_str() {
            "*" => v * r,
            "/" => v.checked_div(r).ok_or("unroll: division by zero")?,
            _ => v.checked_rem(r).ok_or("unroll: division by zero")?,
        };
    }
    Ok(v)
}

fn atom(t: &[String], pos: &mut usize, vars: &HashMap<String, i64>) -> Result<i64, String> {
    let tok = t.get(*pos).ok_or("unroll: expression ends early")?.clone();
    *pos += 1;
    if tok == "(" {
        let v = sum(t, pos, vars)?;
        if t.get(*pos).map(|s| s.as_str()) != Some(")") {
            return Err("unroll: missing )".into());
        }
        *pos += 1;
        return Ok(v);
    }
    if let Ok(n) = tok.parse::<i64>() {
        return Ok(n);
    }
    vars.get(&tok)
        .copied()
        .ok_or_else(|| format!("unroll: unknown name `{tok}`"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expands_nested_loops_with_arithmetic() {
        let src =
            "a\n//@for i in 0..2\n//@for j in 0..N\nx{i*N+j} = y[{i}]; {keep}\n//@end\n//@end\nb";
        let out = expand(src, &[("N", 2)]).unwrap();
        assert_eq!(
            out,
            "a\nx0 = y[0]; {keep}\nx1 = y[0]; {keep}\nx2 = y[1]; {keep}\nx3 = y[1]; {keep}\nb\n"
        );
    }

    #[test]
    fn conditional_blocks() {
        let src = "//@if TA\nx\n//@end\n//@if 1 - TA\ny\n//@end";
        assert_eq!(expand(src, &[("TA", 1)]).unwrap(), "x\n");
        assert_eq!(expand(src, &[("TA", 0)]).unwrap(), "y\n");
    }

    #[test]
    fn reports_unclosed_blocks() {
        assert!(expand("//@for i in 0..2\nx", &[])
            .unwrap_err()
            .contains("no //@end"));
    }
}
