//! Graphviz DOT output: `facetrack graph --dot pipeline.ron | dot -Tsvg > graph.svg`.

use crate::graph::validate::{StageSource, ValidGraph};

fn quote(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// The graph in DOT: one node per stage labelled `name\nkind` (`exec: path`, dashed,
/// for programs), one edge per link labelled with its message type, with the port
/// names at the ends.
pub fn to_dot(graph: &ValidGraph) -> String {
    let mut out = String::from(
        "digraph facetrack {\n    rankdir=LR;\n    node [shape=box, fontname=\"monospace\"];\n    \
         edge [fontname=\"monospace\", fontsize=10];\n",
    );
    for stage in &graph.stages {
        let (second, style) = match &stage.source {
            StageSource::Kind(k) => (k.name.to_string(), ""),
            StageSource::Exec(p) => (format!("exec: {}", p.display()), ", style=dashed"),
        };
        // `\n` (backslash, n) is DOT's centred line break.
        let label = format!("{}\\n{}", escape(&stage.name), escape(&second));
        out.push_str(&format!(
            "    {} [label=\"{label}\"{style}];\n",
            quote(&stage.name)
        ));
    }
    for link in &graph.links {
        out.push_str(&format!(
            "    {} -> {} [label={}, taillabel={}, headlabel={}];\n",
            quote(&link.from.stage),
            quote(&link.to.stage),
            quote(link.message.name()),
            quote(&link.from.port),
            quote(&link.to.port),
        ));
    }
    out.push_str("}\n");
    out
}

fn escape(s: &str) -> String {
    let q = quote(s);
    q[1..q.len() - 1].to_string()
}
