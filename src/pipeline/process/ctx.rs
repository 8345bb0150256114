//! What every chain stage process's loop shares: its graph, node, run folder and
//! restart count ([`Ctx`]), its ports, waiting with heartbeats, frame 0 and the person,
//! and what goes out again when a peer rejoins.

use super::*;

/// What frame 0 gave a model-side stage: the person, or none when frame 0 had no face
/// (the first face then comes from reference-update, [`Acquisitions`]), with this stage's
/// model and the frame size.
pub(super) struct Frame0Person {
    pub(super) person: Option<Person>,
    pub(super) model: FaceModel,
    pub(super) width: usize,
    pub(super) height: usize,
}

impl Frame0Person {
    /// The camera: the person's, or the default for the frame size.
    pub(in crate::pipeline) fn camera(&self) -> crate::model::Camera {
        self.person
            .as_ref()
            .map(|p| p.camera)
            .unwrap_or_else(|| crate::model::Camera::for_image(self.width, self.height))
    }
}

/// What every stage body needs.
pub(in crate::pipeline) struct Ctx<'a> {
    pub(in crate::pipeline) graph: &'a ValidGraph,
    pub(in crate::pipeline) stage: &'a ValidStage,
    pub(in crate::pipeline) node: &'a IpcNode,
    pub(in crate::pipeline) run: RunId,
    /// The run folder ([`recovery`]), when the run has restartable stages.
    pub(in crate::pipeline) run_dir: Option<PathBuf>,
    /// This process's restart count (0: the first process of the stage).
    pub(in crate::pipeline) restart: u32,
    /// What goes out again when a restarted peer rejoins ([`Wake::Recovery`]).
    pub(super) resend: RefCell<Vec<Rc<dyn Resend>>>,
    /// Busy or waiting, for the launcher's stall check.
    pub(super) beat: Option<recovery::Beat>,
    /// How long a wait polls before it parks (the graph's `waiting`).
    pub(super) spin: std::time::Duration,
}

/// An output whose last messages can be sent again after a peer restarted.
pub(super) trait Resend {
    /// Sends them again; returns how many.
    fn send_again(&self) -> Result<usize, IpcError>;
}

impl<T: Message> Resend for Publisher<T> {
    fn send_again(&self) -> Result<usize, IpcError> {
        self.resend()
    }
}

impl Ctx<'_> {
    pub(in crate::pipeline) fn name(&self) -> &str {
        &self.stage.name
    }

    /// Whether this stage may be restarted: it then keeps what its next process needs
    /// in the run folder.
    pub(in crate::pipeline) fn restartable(&self) -> bool {
        self.run_dir.is_some() && self.stage.restart.restarts()
    }

    /// Whether any stage of the run may be restarted: every stage then keeps its last
    /// messages, to send them again when the restarted one rejoins.
    pub(in crate::pipeline) fn recovering_run(&self) -> bool {
        self.run_dir.is_some() && self.graph.stages.iter().any(|s| s.restart.restarts())
    }

    /// How many final states to keep for sending again: the capture's frames in flight,
    /// plus one.
    pub(in crate::pipeline) fn keep_finals(&self) -> usize {
        let window = crate::pipeline::stages::max_in_flight(self.graph) as usize;
        window + 1
    }

    /// The publisher of output `port`, keeping its last `keep` messages for a restart
    /// of a peer (in a run with restartable stages).
    pub(in crate::pipeline) fn publisher_keeping<T: Message>(
        &self,
        port: &str,
        keep: usize,
    ) -> Result<Rc<Publisher<T>>, ProcessError> {
        let p = Rc::new(self.publisher::<T>(port)?);
        if self.recovering_run() && keep > 0 {
            p.keep_last(keep);
            self.resend.borrow_mut().push(p.clone());
        }
        Ok(p)
    }

    /// Handles the run's recovery event: sends the kept messages again.
    pub(in crate::pipeline) fn on_recovery(&self) -> Result<(), ProcessError> {
        if !self.node.take_recovery()? {
            return Ok(());
        }
        let mut n = 0;
        for r in self.resend.borrow().iter() {
            n += r.send_again()?;
        }
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "a restarted stage rejoined: sent {n} message(s) again");
        let _ = out.flush();
        Ok(())
    }

    /// Parks on `waiter` until it wakes, telling the stall check that the stage waits
    /// meanwhile.
    pub(in crate::pipeline) fn park(&self, waiter: &Waiter) -> Result<Wake, ProcessError> {
        if let Some(b) = &self.beat {
            b.waiting("its next message")?;
        }
        let wake = waiter.wait_until(None);
        if let Some(b) = &self.beat {
            b.busy()?;
        }
        Ok(wake?)
    }

    /// [`next`], handling the run's recovery event while waiting.
    pub(super) fn next<I: Inbound>(
        &self,
        input: &I,
        waiter: &Waiter,
        what: &str,
    ) -> Result<Option<(I::Item, u64)>, ProcessError> {
        next_with(
            input,
            waiter,
            what,
            self.beat.as_ref(),
            std::time::Duration::ZERO,
            &|| self.on_recovery(),
        )
    }

    /// [`Ctx::next`] for an answer due within microseconds (a patch after its request):
    /// polls for the graph's `waiting.spin_us` before it parks. The other waits (the next
    /// frame's state, a final state) last about a frame period and park at once: a spin
    /// there would only burn the core the working stage needs.
    pub(super) fn next_soon<I: Inbound>(
        &self,
        input: &I,
        waiter: &Waiter,
        what: &str,
    ) -> Result<Option<(I::Item, u64)>, ProcessError> {
        next_with(input, waiter, what, self.beat.as_ref(), self.spin, &|| {
            self.on_recovery()
        })
    }

    /// Frame 0 from `frames` (a restarted process skips the frames in flight before it:
    /// the capture keeps frame 0 in flight until frame 1 is finished). `None`: the run
    /// ended first.
    pub(super) fn frame0(
        &self,
        frames: &FrameSubscriber,
        waiter: &Waiter,
        rec: &mut Recorder,
    ) -> Result<Option<crate::pipeline::ipc::Frame>, ProcessError> {
        loop {
            let Some((f, _)) = self.next(frames, waiter, "frame 0")? else {
                return Ok(None);
            };
            rec.count_received(1);
            if f.seq() == 0 {
                return Ok(Some(f));
            }
        }
    }

    /// The person kept in the run folder by this stage's earlier process, if any.
    pub(super) fn kept_person(&self) -> Result<Option<Frame0Person>, ProcessError> {
        let Some(dir) = self.run_dir.as_ref().filter(|_| self.restart > 0) else {
            return Ok(None);
        };
        let Some(p) = recovery::load_person(dir, self.name())? else {
            return Ok(None);
        };
        let mut models = std::collections::HashMap::new();
        let model = stage_model(&self.stage.name, &self.stage.params, &mut models)?;
        Ok(Some(Frame0Person {
            person: p
                .init
                .map(|init| Person::new(model.clone(), init, p.width, p.height)),
            model,
            width: p.width,
            height: p.height,
        }))
    }

    /// The acquisitions of the run (the trackers reference-update trains on faces it
    /// finds), in the run folder.
    pub(super) fn acquisitions(&self) -> Option<std::sync::Arc<dyn Acquisitions>> {
        self.run_dir.as_ref().map(|d| {
            std::sync::Arc::new(DirAcquisitions::new(d)) as std::sync::Arc<dyn Acquisitions>
        })
    }

    /// Whether reference-update looks for a face again (its `reacquire`).
    pub(super) fn reacquires(&self) -> bool {
        self.graph
            .stages
            .iter()
            .filter(|s| s.kind_name() == "reference-update")
            .all(reacquire_param)
    }

    pub(super) fn publisher<T: Message>(&self, port: &str) -> Result<Publisher<T>, ProcessError> {
        let cfg = service_config(self.graph, &self.stage.name, port);
        Ok(self.node.publisher::<T>(port, &cfg)?)
    }

    /// A publisher of output `port` (one that answers an input, `PortSpec::answers`) on
    /// the service of stage `to`'s answers ([`ValidGraph::service_port`]).
    pub(super) fn answer_publisher<T: Message>(
        &self,
        port: &str,
        to: &str,
    ) -> Result<Publisher<T>, ProcessError> {
        let cfg = service_config(self.graph, &self.stage.name, port);
        let service = self.graph.service_port(&self.stage.name, port, to);
        Ok(self.node.publisher::<T>(&service, &cfg)?)
    }

    /// Subscribers to every link into input `port`, with each link's source stage.
    pub(super) fn subscribers<T: Message>(
        &self,
        port: &str,
    ) -> Result<Vec<(String, Subscriber<T>)>, ProcessError> {
        let mut subs = Vec::new();
        for l in self.graph.links_to(&self.stage.name, port) {
            let cfg = service_config(self.graph, &l.from.stage, &l.from.port);
            subs.push((
                l.from.stage.clone(),
                self.node.subscriber::<T>(
                    &l.from.stage,
                    &self
                        .graph
                        .service_port(&l.from.stage, &l.from.port, &self.stage.name),
                    &cfg,
                )?,
            ));
        }
        Ok(subs)
    }

    /// The one subscriber of input `port` (the validator allows one link unless `many`).
    pub(super) fn subscriber<T: Message>(
        &self,
        port: &str,
    ) -> Result<Option<Subscriber<T>>, ProcessError> {
        Ok(self
            .subscribers::<T>(port)?
            .into_iter()
            .next()
            .map(|(_, s)| s))
    }

    /// The one subscriber of the required input `port`, with the name of its link (for
    /// hop latencies).
    pub(super) fn linked<T: Message>(
        &self,
        port: &str,
    ) -> Result<(Subscriber<T>, String), ProcessError> {
        let (from, sub) = self
            .subscribers::<T>(port)?
            .into_iter()
            .next()
            .ok_or_else(|| StageError::Protocol(format!("input `{port}` is not linked")))?;
        Ok((sub, self.link_name(&from, port)))
    }

    pub(in crate::pipeline) fn frame_subscriber_of(
        &self,
        stage: &str,
        port: &str,
    ) -> Result<FrameSubscriber, ProcessError> {
        let cfg = service_config(self.graph, stage, port);
        Ok(self.node.frame_subscriber(stage, port, &cfg)?)
    }

    pub(super) fn frames(&self, port: &str) -> Result<FrameSubscriber, ProcessError> {
        let l = self
            .graph
            .links_to(&self.stage.name, port)
            .next()
            .ok_or_else(|| StageError::Protocol(format!("input `{port}` is not linked")))?;
        self.frame_subscriber_of(&l.from.stage, &l.from.port)
    }

    /// The name of link `from -> this.port`, for hop latencies.
    pub(in crate::pipeline) fn link_name(&self, from: &str, port: &str) -> String {
        self.graph
            .links_to(&self.stage.name, port)
            .find(|l| l.from.stage == from)
            .map(|l| {
                format!(
                    "{}.{} -> {}.{}",
                    l.from.stage, l.from.port, l.to.stage, l.to.port
                )
            })
            .unwrap_or_else(|| format!("{from} -> {}.{port}", self.stage.name))
    }

    /// The person the graph tracks: the init file of its CCA stages (all the same) and
    /// the model of this stage, with the camera for frames of `width`×`height`. No
    /// person when the initialisation is `auto`, frame 0 has no face and reference-update
    /// looks for one on the next frames (as `facetrack track` does).
    ///
    /// The initialisation (loading the landmark model, detecting, fitting) is not work on
    /// a message: the stall check (`stall_ms`) does not time it (a stopped stage is still
    /// found stalled); it times the stage again from the end of it. Under load the first
    /// frame's initialisation of seven processes at once took over `stall_ms` (10 s), and a
    /// stage killed then could not take over: frame 0 had gone.
    pub(super) fn person(
        &self,
        frame0: &crate::pipeline::ipc::Frame,
    ) -> Result<Frame0Person, ProcessError> {
        if let Some(b) = &self.beat {
            b.untimed("the initialisation on frame 0")?;
        }
        let person = self.initialise(frame0);
        if let Some(b) = &self.beat {
            b.busy()?;
        }
        person
    }

    pub(super) fn initialise(
        &self,
        frame0: &crate::pipeline::ipc::Frame,
    ) -> Result<Frame0Person, ProcessError> {
        let mut models = std::collections::HashMap::new();
        let model = stage_model(&self.stage.name, &self.stage.params, &mut models)?;
        let view0 = frame0.checked_view().map_err(StageError::from)?;
        let source = self.graph_init()?;
        // Every stage process finds the same state: the same frame, the same code.
        let init = match resolve_init(
            &self.stage.name,
            &source,
            &model,
            &view0,
            &self.input_name(),
        ) {
            Ok(init) => Some(init),
            Err(PipelineError::Initialise { source, .. })
                if matches!(*source, InitialiseError::NoFace { .. })
                    && self.reacquires()
                    && self.trained_file().is_none() =>
            {
                None
            }
            Err(e) => return Err(e.into()),
        };
        let (width, height) = (frame0.width() as usize, frame0.height() as usize);
        if let Some(dir) = self.run_dir.as_ref().filter(|_| self.restartable()) {
            let kept = PersonFile {
                init: init.clone(),
                width,
                height,
            };
            recovery::save_person(dir, self.name(), &kept)?;
        }
        Ok(Frame0Person {
            person: init.map(|init| Person::new(model.clone(), init, width, height)),
            model,
            width,
            height,
        })
    }

    /// The capture's input, for messages.
    pub(super) fn input_name(&self) -> String {
        self.graph
            .stages
            .iter()
            .find(|s| s.kind_name() == "capture")
            .and_then(|s| str_param(&s.params, "input"))
            .unwrap_or("the video")
            .to_string()
    }

    /// The `init` of the graph's CCA stages, which must all be the same.
    pub(super) fn graph_init(&self) -> Result<InitSource, ProcessError> {
        let mut first: Option<(&ValidStage, InitSource)> = None;
        for s in &self.graph.stages {
            if !matches!(&s.source, StageSource::Kind(k) if sfi_of_kind(k.name).is_some()) {
                continue;
            }
            let init = init_source(&s.name, &s.params)?;
            match &first {
                None => first = Some((s, init)),
                Some((f, i)) if *i != init => {
                    return Err(StageError::Protocol(format!(
                        "the init of `{}` (`{init}`) differs from that of `{}` (`{i}`): the \
                         stages must track one person",
                        s.name, f.name
                    ))
                    .into())
                }
                Some(_) => {}
            }
        }
        first.map(|(_, i)| i).ok_or_else(|| {
            StageError::Protocol(
                "the graph has no CCA stage (whose `init` names the person)".into(),
            )
            .into()
        })
    }

    /// The trained-model file of the graph's CCA stages, if they load one.
    pub(super) fn trained_file(&self) -> Option<PathBuf> {
        self.graph
            .stages
            .iter()
            .filter(|s| matches!(&s.source, StageSource::Kind(k) if sfi_of_kind(k.name).is_some()))
            .find_map(|s| str_param(&s.params, "trained").map(PathBuf::from))
    }

    pub(super) fn config(&self) -> TrackerConfig {
        let mut c = TrackerConfig::default();
        if let Some(n) = self.stage.params.get("iterations").and_then(Value::as_int) {
            c.iterations = n.max(1) as usize;
        }
        if let Some(a) = self.stage.params.get("alpha").and_then(Value::as_f64) {
            c.alpha = a;
        }
        c
    }

    pub(in crate::pipeline) fn ready(&self) -> Result<(), ProcessError> {
        Ok(crate::pipeline::control::send_ready()?)
    }
}
