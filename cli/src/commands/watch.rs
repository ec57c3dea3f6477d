//! `hopbench watch`: the live speed and current in the terminal, from the daemon's
//! subscription. `q` or Esc quits; `--plain` prints one line per sample instead.
use std::collections::VecDeque;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use ratatui::crossterm::event::{self, Event, KeyCode};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Style};
use ratatui::symbols;
use ratatui::text::Line;
use ratatui::widgets::{Axis, Block, Chart, Dataset, GraphType, Paragraph};

use super::daemon::{runtime, ConnectArgs};
use super::Global;
use hopbench_daemon::api::{LiveMessage, Reply, Request};

/// Arguments of `hopbench watch`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Seconds of device time shown.
    #[arg(long, default_value_t = 2.0)]
    pub window: f64,
    /// Print one line per message instead of drawing (no terminal needed).
    #[arg(long)]
    pub plain: bool,
    /// Where the daemon is.
    #[command(flatten)]
    pub connect: ConnectArgs,
}

struct View {
    speed: VecDeque<(f64, f64)>,
    current: VecDeque<(f64, f64)>,
    phase: String,
    job: String,
    lagged: u64,
    window: f64,
}

impl View {
    fn push(&mut self, t: f64, w: f64, i: f64) {
        self.speed.push_back((t, w));
        self.current.push_back((t, i));
        while self
            .speed
            .front()
            .is_some_and(|&(t0, _)| t - t0 > self.window)
        {
            self.speed.pop_front();
            self.current.pop_front();
        }
    }

    fn bounds(data: &VecDeque<(f64, f64)>) -> ([f64; 2], [f64; 2]) {
        let t0 = data.front().map_or(0.0, |p| p.0);
        let t1 = data.back().map_or(1.0, |p| p.0).max(t0 + 1e-3);
        let (lo, hi) = data.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
            (lo.min(p.1), hi.max(p.1))
        });
        let (lo, hi) = if lo > hi {
            (0.0, 1.0)
        } else {
            (lo.min(0.0), hi.max(lo + 1e-3))
        };
        ([t0, t1], [lo, hi])
    }

    fn draw(&self, f: &mut ratatui::Frame) {
        let [head, top, bottom] = Layout::vertical([
            Constraint::Length(1),
            Constraint::Percentage(50),
            Constraint::Percentage(50),
        ])
        .areas(f.area());
        f.render_widget(
            Paragraph::new(format!(
                "phase {} · {} · {} dropped (slow terminal) · q quits",
                self.phase, self.job, self.lagged
            )),
            head,
        );
        for (area, data, title, color) in [
            (top, &self.speed, "speed [rad/s]", Color::Cyan),
            (bottom, &self.current, "current [A]", Color::Yellow),
        ] {
            let points: Vec<(f64, f64)> = data.iter().copied().collect();
            let (x, y) = Self::bounds(data);
            let ds = Dataset::default()
                .marker(symbols::Marker::Braille)
                .graph_type(GraphType::Line)
                .style(Style::default().fg(color))
                .data(&points);
            let chart = Chart::new(vec![ds])
                .block(Block::bordered().title(title))
                .x_axis(Axis::default().bounds(x).labels([
                    Line::from(format!("{:.2} s", x[0])),
                    Line::from(format!("{:.2} s", x[1])),
                ]))
                .y_axis(Axis::default().bounds(y).labels([
                    Line::from(format!("{:.1}", y[0])),
                    Line::from(format!("{:.1}", y[1])),
                ]));
            f.render_widget(chart, area);
        }
    }
}

/// Subscribes and draws until quit or the daemon goes away.
pub fn run(args: Args, _global: &Global) -> anyhow::Result<ExitCode> {
    runtime()?.block_on(async {
        let mut c = args.connect.connect().await?;
        c.send(&Request::Subscribe).await?;
        match c.next().await? {
            Some(Reply::Subscribed { .. }) => {}
            Some(Reply::Error { message, .. }) => anyhow::bail!("the daemon refused: {message}"),
            other => anyhow::bail!("unexpected answer to subscribe: {other:?}"),
        }
        if args.plain {
            while let Some(reply) = c.next().await? {
                if let Reply::Live(m) = reply {
                    outln!("{}", serde_json::to_string(&m)?);
                }
            }
            return Ok(ExitCode::SUCCESS);
        }
        let mut view = View {
            speed: VecDeque::new(),
            current: VecDeque::new(),
            phase: "-".into(),
            job: "no job".into(),
            lagged: 0,
            window: args.window.max(0.05),
        };
        let mut terminal = ratatui::init();
        let mut last_draw = Instant::now() - Duration::from_secs(1);
        let result = loop {
            let next = tokio::time::timeout(Duration::from_millis(50), c.next()).await;
            match next {
                Ok(Ok(Some(Reply::Live(m)))) => match m {
                    LiveMessage::Telemetry(t) => {
                        view.phase = format!("{:?}", t.phase).to_lowercase();
                        view.push(
                            t.time_us as f64 * 1e-6,
                            f64::from(t.speed_rad_s),
                            f64::from(t.current_a),
                        );
                    }
                    LiveMessage::Job(j) => {
                        view.job = format!(
                            "job {} {} {}/{}",
                            j.id,
                            j.spec.describe(),
                            j.progress.done,
                            j.progress.total
                        )
                    }
                    LiveMessage::Lagged { missed } => view.lagged += missed,
                    _ => {}
                },
                Ok(Ok(Some(_))) => {}
                Ok(Ok(None)) => break Ok(()),
                Ok(Err(e)) => break Err(anyhow::Error::from(e)),
                Err(_) => {}
            }
            if event::poll(Duration::ZERO)? {
                if let Event::Key(k) = event::read()? {
                    if matches!(k.code, KeyCode::Char('q') | KeyCode::Esc) {
                        break Ok(());
                    }
                }
            }
            if last_draw.elapsed() >= Duration::from_millis(50) {
                terminal.draw(|f| view.draw(f))?;
                last_draw = Instant::now();
            }
        };
        ratatui::restore();
        result.map(|()| ExitCode::SUCCESS)
    })
}
