//! The checks of a graph's links: each end names a stage and a port of the right
//! direction and message type, every required input is linked (reference-update's `end`
//! too when a `landmarks` stage holds its final states back), and every stage is
//! reachable from a source (a stage whose required inputs are unlinked), else the cycle
//! that has no source is named.

use super::*;

fn split_endpoint(endpoint: &str) -> Option<(&str, &str)> {
    let (stage, port) = endpoint.split_once('.')?;
    let ok = |s: &str| !s.is_empty() && !s.contains('.') && !s.chars().any(char::is_whitespace);
    (ok(stage) && ok(port)).then_some((stage, port))
}

pub(super) fn validate_links(
    ctx: &Ctx,
    graph: &Graph,
    stages: &[ValidStage],
) -> Result<Vec<ResolvedLink>, GraphError> {
    let mut out: Vec<ResolvedLink> = Vec::with_capacity(graph.links.len());
    for (i, link) in graph.links.iter().enumerate() {
        let mut ends = Vec::with_capacity(2);
        for (is_to, endpoint) in [(false, link.from()), (true, link.to())] {
            let at = ctx.loc.link(i, is_to);
            let direction = if is_to { Direction::In } else { Direction::Out };
            let Some((stage_name, port_name)) = split_endpoint(endpoint) else {
                return Err(ctx.err(
                    at,
                    Problem::MalformedEndpoint {
                        endpoint: endpoint.into(),
                    },
                    "a link endpoint is \"stage.port\", e.g. (\"capture.frames\", \
                     \"patch-warp.frames\")"
                        .into(),
                ));
            };
            let Some(stage) = stages.iter().find(|s| s.name == stage_name) else {
                return Err(ctx.err(
                    at,
                    Problem::UnknownStage {
                        stage: stage_name.into(),
                        reference: endpoint.into(),
                    },
                    format!("stages: {}", list(stages.iter().map(|s| &s.name))),
                ));
            };
            let Some(port) = stage.port(port_name, direction) else {
                let other = stage.port(port_name, opposite(direction));
                let hint = match other {
                    Some(_) => format!(
                        "\"{endpoint}\" is an {} port; a link goes from an output to an \
                         input: (\"stage.output\", \"stage.input\"). {} ports of \"{stage_name}\": {}",
                        opposite(direction),
                        capital(direction),
                        port_list(&stage.ports, direction)
                    ),
                    None => format!(
                        "{} ports of \"{stage_name}\" ({}): {}",
                        capital(direction),
                        stage.kind_name(),
                        port_list(&stage.ports, direction)
                    ),
                };
                return Err(ctx.err(
                    at,
                    Problem::UnknownPort {
                        stage: stage_name.into(),
                        port: port_name.into(),
                        direction,
                    },
                    hint,
                ));
            };
            ends.push((
                Endpoint {
                    stage: stage_name.into(),
                    port: port_name.into(),
                },
                port,
            ));
        }
        let (to, to_port) = ends.pop().expect("two endpoints");
        let (from, from_port) = ends.pop().expect("two endpoints");
        if from_port.message != to_port.message {
            return Err(ctx.err(
                ctx.loc.link(i, true),
                Problem::TypeMismatch {
                    from: from.to_string(),
                    to: to.to_string(),
                    from_type: from_port.message,
                    to_type: to_port.message,
                },
                format!(
                    "link \"{from}\" to an input taking {}, or feed \"{to}\" from an output \
                     sending {}",
                    from_port.message, to_port.message
                ),
            ));
        }
        if out.iter().any(|l| l.from == from && l.to == to) {
            return Err(ctx.err(
                ctx.loc.link(i, false),
                Problem::DuplicateLink {
                    from: from.to_string(),
                    to: to.to_string(),
                },
                "remove one of the two identical links".into(),
            ));
        }
        if !to_port.many {
            if let Some(first) = out.iter().find(|l| l.to == to) {
                return Err(ctx.err(
                    ctx.loc.link(i, true),
                    Problem::FanIn {
                        to: to.to_string(),
                        first: first.from.to_string(),
                    },
                    format!(
                        "remove one of the links into \"{to}\"; to merge streams, add a stage \
                         with a `many` input"
                    ),
                ));
            }
        }
        out.push(ResolvedLink {
            from,
            to,
            message: from_port.message,
        });
    }
    Ok(out)
}

fn opposite(d: Direction) -> Direction {
    match d {
        Direction::In => Direction::Out,
        Direction::Out => Direction::In,
    }
}

fn capital(d: Direction) -> &'static str {
    match d {
        Direction::In => "Input",
        Direction::Out => "Output",
    }
}

pub(super) fn check_inputs(
    ctx: &Ctx,
    stages: &[ValidStage],
    links: &[ResolvedLink],
) -> Result<(), GraphError> {
    for (i, stage) in stages.iter().enumerate() {
        for port in &stage.ports {
            if port.direction != Direction::In || !port.required {
                continue;
            }
            let fed = links
                .iter()
                .any(|l| l.to.stage == stage.name && l.to.port == port.name);
            if fed {
                continue;
            }
            let sources: Vec<String> = stages
                .iter()
                .filter(|s| s.name != stage.name)
                .flat_map(|s| {
                    s.ports
                        .iter()
                        .filter(|p| p.direction == Direction::Out && p.message == port.message)
                        .map(move |p| format!("\"{}.{}\"", s.name, p.name))
                })
                .collect();
            return Err(ctx.err(
                ctx.loc.stage(i),
                Problem::UnconnectedInput {
                    stage: stage.name.clone(),
                    port: port.name.clone(),
                },
                format!(
                    "add a link (\"stage.output\", \"{}.{}\") from an output sending {}: {}",
                    stage.name,
                    port.name,
                    port.message,
                    list(sources)
                ),
            ));
        }
    }
    Ok(())
}

/// A `landmarks` stage that feeds a reference-update's `observations` and holds final
/// states back (`report_lag` > 0, its default) needs that reference-update's optional
/// `end` input linked: without the end of the stream the last final states are never
/// sent, and the run never ends.
pub(super) fn check_report_lag(
    ctx: &Ctx,
    stages: &[ValidStage],
    links: &[ResolvedLink],
) -> Result<(), GraphError> {
    let into = |stage: &str, port: &str| {
        links
            .iter()
            .filter(|l| l.to.stage == stage && l.to.port == port)
            .map(|l| l.from.stage.clone())
            .collect::<Vec<_>>()
    };
    for (i, ru) in stages.iter().enumerate() {
        if ru.kind_name() != "reference-update" || !into(&ru.name, "end").is_empty() {
            continue;
        }
        let lagging = into(&ru.name, "observations").into_iter().find_map(|from| {
            let lm = stages.iter().find(|s| s.name == from)?;
            let lag = lm.report_lag();
            (lag > 0).then(|| (lm.name.clone(), lag))
        });
        let Some((lm, lag)) = lagging else {
            continue;
        };
        let capture = stages
            .iter()
            .find(|s| s.kind_name() == "capture")
            .map_or("capture", |s| s.name.as_str());
        return Err(ctx.err(
            ctx.loc.stage(i),
            Problem::UnconnectedInput {
                stage: ru.name.clone(),
                port: "end".into(),
            },
            format!(
                "stage \"{lm}\" has `report_lag` {lag}: \"{}\" sends each final state {lag} \
                 frames late and must know when the stream ends to send the last ones; add \
                 the link (\"{capture}.end\", \"{}.end\"), or set \"report_lag\": 0 on \"{lm}\"",
                ru.name, ru.name
            ),
        ));
    }
    Ok(())
}

pub(super) fn check_reachable(
    ctx: &Ctx,
    stages: &[ValidStage],
    links: &[ResolvedLink],
) -> Result<(), GraphError> {
    let index: HashMap<&str, usize> = stages
        .iter()
        .enumerate()
        .map(|(i, s)| (s.name.as_str(), i))
        .collect();
    let mut succ: Vec<Vec<usize>> = vec![Vec::new(); stages.len()];
    let mut has_input = vec![false; stages.len()];
    for l in links {
        let (a, b) = (index[l.from.stage.as_str()], index[l.to.stage.as_str()]);
        succ[a].push(b);
        // A link into an optional input (e.g. capture's `done` feedback) does not stop a
        // stage from being a source.
        let required = stages[b]
            .ports
            .iter()
            .any(|p| p.direction == Direction::In && p.name == l.to.port && p.required);
        if required {
            has_input[b] = true;
        }
    }
    let mut reached = vec![false; stages.len()];
    let mut stack: Vec<usize> = (0..stages.len()).filter(|&i| !has_input[i]).collect();
    for &s in &stack {
        reached[s] = true;
    }
    while let Some(n) = stack.pop() {
        for &m in &succ[n] {
            if !reached[m] {
                reached[m] = true;
                stack.push(m);
            }
        }
    }
    let Some(first) = (0..stages.len()).find(|&i| !reached[i]) else {
        return Ok(());
    };
    // Walk predecessors among unreached stages until one repeats: that is a cycle.
    let mut pred: Vec<Vec<usize>> = vec![Vec::new(); stages.len()];
    for (a, bs) in succ.iter().enumerate() {
        for &b in bs {
            pred[b].push(a);
        }
    }
    let mut walk = vec![first];
    let mut cur = first;
    let cycle_start = loop {
        let Some(&p) = pred[cur].iter().find(|&&p| !reached[p]) else {
            break None;
        };
        if let Some(pos) = walk.iter().position(|&w| w == p) {
            break Some(pos);
        }
        walk.push(p);
        cur = p;
    };
    let mut cycle: Vec<usize> = match cycle_start {
        Some(pos) => walk[pos..].to_vec(),
        None => walk.clone(),
    };
    cycle.reverse();
    // Start at the stage that comes first in the file.
    if let Some(min_pos) = (0..cycle.len()).min_by_key(|&k| cycle[k]) {
        cycle.rotate_left(min_pos);
    }
    if let Some(&c0) = cycle.first() {
        cycle.push(c0);
    }
    let names: Vec<&str> = cycle.iter().map(|&i| stages[i].name.as_str()).collect();
    let stage = names.first().copied().unwrap_or(&stages[first].name);
    let stage_index = index[stage];
    Err(ctx.err(
        ctx.loc.stage(stage_index),
        Problem::CycleWithoutSource {
            stage: stage.to_string(),
            cycle: names.join(" -> "),
        },
        format!(
            "feed the cycle from a source stage (one with no connected input, e.g. capture: \
             add a link from {}), or break it",
            list(
                stages
                    .iter()
                    .enumerate()
                    .filter(|&(i, _)| !has_input[i])
                    .map(|(_, s)| format!("\"{}\"", s.name))
            )
        ),
    ))
}
