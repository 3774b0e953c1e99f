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
//!
//! `//@input NAME BINDING` declares a read-only f32 tensor input (`Access::Input`) and its
//! accessors `NAME(i) -> f32`, `NAME4(i4) -> vec4<f32>` (element i, vec4 index i4) and
//! `NAME_quad(q, n) -> vec4<f32>` (elements 4q .. 4q + 3, zeros from element n on): with
//! the define TEX = 1 the binding is a flat texture copy of the tensor (texel t at
//! (t % TEXW, t / TEXW), see `Gpu::buffer_to_texture`) bound as a read-only storage texture,
//! else a storage buffer. On llvmpipe a texel read was ~6x cheaper per float than a
//! storage-buffer load (2-vCPU EPYC, docs/engine.md#kernels).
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
        } else if let Some(decl) = line.trim().strip_prefix("//@input ") {
            out.push_str(&input_decl(decl, vars)?);
            i += 1;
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

/// The binding and accessors of one `//@input NAME BINDING`.
fn input_decl(decl: &str, vars: &HashMap<String, i64>) -> Result<String, String> {
    let mut words = decl.split_whitespace();
    let (Some(name), Some(binding), None) = (words.next(), words.next(), words.next()) else {
        return Err(format!("unroll: bad input declaration `{decl}`"));
    };
    let binding: u32 = binding
        .parse()
        .map_err(|_| format!("unroll: bad binding in `{decl}`"))?;
    let tex = vars.get("TEX").copied().unwrap_or(0) != 0;
    // whole quads in one read; the tail of a length that is not a multiple of 4 element-wise
    let quad = format!(
        "fn {name}_quad(q: u32, n: u32) -> vec4<f32> {{\n\
         \x20   if (4u * q + 3u < n) {{ return {name}4(q); }}\n\
         \x20   var v = vec4<f32>(0.0);\n\
         \x20   for (var c = 0u; c < 4u; c++) {{ if (4u * q + c < n) {{ v[c] = {name}(4u * q + c); }} }}\n\
         \x20   return v;\n\
         }}\n"
    );
    let access = if tex {
        let w = vars
            .get("TEXW")
            .ok_or_else(|| format!("unroll: `{decl}` with TEX = 1 needs TEXW"))?;
        format!(
            "@group(0) @binding({binding}) var {name}_tex: texture_storage_2d<rgba32float, read>;\n\
             fn {name}4(i4: u32) -> vec4<f32> {{ return textureLoad({name}_tex, vec2<u32>(i4 % {w}u, i4 / {w}u)); }}\n\
             fn {name}(i: u32) -> f32 {{ return {name}4(i / 4u)[i % 4u]; }}\n"
        )
    } else {
        format!(
            "@group(0) @binding({binding}) var<storage, read> {name}_buf: array<f32>;\n\
             fn {name}(i: u32) -> f32 {{ return {name}_buf[i]; }}\n\
             fn {name}4(i4: u32) -> vec4<f32> {{ let i = i4 * 4u; return vec4<f32>({name}_buf[i], {name}_buf[i + 1u], {name}_buf[i + 2u], {name}_buf[i + 3u]); }}\n"
        )
    };
    Ok(access + &quad)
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
    // comments are left alone (they may hold braces like `end_{k-1}`)
    if vars.is_empty() || !line.contains('{') || line.trim_start().starts_with("//") {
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
    fn input_declarations() {
        let buf = expand("//@input x 2", &[]).unwrap();
        assert!(buf.contains("@binding(2) var<storage, read> x_buf: array<f32>;"));
        assert!(buf.contains("fn x(i: u32) -> f32") && buf.contains("fn x4(i4: u32)"));
        assert!(buf.contains("fn x_quad(q: u32, n: u32) -> vec4<f32>"));
        let tex = expand("//@input x 2", &[("TEX", 1), ("TEXW", 1024)]).unwrap();
        assert!(tex.contains("@binding(2) var x_tex: texture_storage_2d<rgba32float, read>;"));
        assert!(tex.contains("i4 % 1024u"));
        assert!(expand("//@input x", &[]).is_err());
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
