//! SIGTERM under load against the real binary: `bevvlm serve` on loopback, several client tasks
//! sending Plan continuously (each call with a deadline), then `kill -TERM`.
//!
//! Checks: the process exits 0 within the drain bound; every call the server accepted was
//! answered OK (the only other answer allowed is UNAVAILABLE: refused while draining, or the
//! connection refused after exit); no call hangs; after the signal, health never reports SERVING
//! again (NOT_SERVING, or the connection is refused).

mod common;

use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use bevvlm::proto::PlanRequest;
use bevvlm::proto::planner_client::PlannerClient;
use common::ServerProcess;
use tonic::Code;
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

const DRAIN_TIMEOUT_S: u64 = 10;
const CLIENT_TASKS: usize = 4;
/// Deadline each call carries (grpc-timeout).
const CALL_DEADLINE: Duration = Duration::from_secs(10);
/// Client-side hard bound: a call still running after this counts as hung.
const HANG_BOUND: Duration = Duration::from_secs(15);

fn request(seed: u64) -> PlanRequest {
    common::synth_request(seed, 100, 64)
}

#[derive(Default)]
struct Counts {
    ok: AtomicU64,
    ok_after_signal: AtomicU64,
    unavailable: AtomicU64,
    unavailable_before_signal: AtomicU64,
    other: AtomicU64,
    /// After the signal: the client's connection went away under a call it had just sent
    /// (h2 GOAWAY racing a new stream); never admitted, checked against the server's log.
    connection_closed: AtomicU64,
    hung: AtomicU64,
    /// Refusals by code and message.
    refusals: std::sync::Mutex<std::collections::BTreeMap<String, u64>>,
    /// Accepted but not OK, by code and message (with the time since the signal).
    others: std::sync::Mutex<Vec<String>>,
}

/// Whether an error means the call was never admitted (so it needs no OK):
/// - UNAVAILABLE from the admission check ("... the server is draining" from `check_accepting`);
/// - UNAVAILABLE from the transport (connection refused / reset before the call was sent);
/// - CANCELLED "operation was canceled": hyper's client never dispatched the call because its
///   connection was closing (GOAWAY) - it did not reach a handler.
///
/// Not a refusal: UNAVAILABLE "the server is draining" from the batcher, which comes after the
/// request passed admission (it was accepted, then dropped), and any other code.
fn refused(s: &tonic::Status) -> bool {
    match s.code() {
        Code::Unavailable => s.message() != "unavailable: the server is draining",
        Code::Cancelled => s.message() == "operation was canceled",
        _ => false,
    }
}

async fn health_status(ch: Channel) -> Result<i32, tonic::Status> {
    let mut h = HealthClient::new(ch);
    let mut req = tonic::Request::new(HealthCheckRequest {
        service: "bevvlm.v1.Planner".into(),
    });
    req.set_timeout(Duration::from_secs(1));
    match tokio::time::timeout(Duration::from_secs(2), h.check(req)).await {
        Ok(r) => r.map(|r| r.into_inner().status),
        Err(_) => Err(tonic::Status::deadline_exceeded("health check hung")),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_drains_and_exits_zero() {
    // The server binds port 0 and its log names the ports: no race with another process
    // taking a port picked here before the server binds it.
    let mut guard = ServerProcess::spawn(
        &[
            "--planner",
            "lane-follow",
            "--max-batch-size",
            "1",
            "--drain-timeout-s",
            &DRAIN_TIMEOUT_S.to_string(),
        ],
        "warn,bevvlm=info",
    );
    let pid = guard.pid();
    let endpoint = Endpoint::from_shared(format!("http://{}", guard.grpc))
        .unwrap()
        .connect_timeout(Duration::from_secs(1));

    // SERVING, bounded.
    let t = Instant::now();
    loop {
        assert!(
            guard.child.try_wait().unwrap().is_none(),
            "server exited early; log: {}",
            guard.log_text()
        );
        if let Ok(ch) = endpoint.connect().await
            && health_status(ch).await.ok() == Some(ServingStatus::Serving as i32)
        {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "not SERVING in 60 s");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    eprintln!("SERVING after {:.2} s", t.elapsed().as_secs_f64());

    let counts = Arc::new(Counts::default());
    let signalled = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    for task in 0..CLIENT_TASKS {
        // One connection per task.
        let ch = endpoint.connect_lazy();
        let (counts, signalled, stop) = (counts.clone(), signalled.clone(), stop.clone());
        let reqs: Vec<PlanRequest> = (0..4).map(|i| request(task as u64 * 10 + i)).collect();
        tasks.push(tokio::spawn(async move {
            let mut c = PlannerClient::new(ch).max_encoding_message_size(16 << 20);
            let mut i = 0usize;
            // Bounded loop: at most 100k calls per task.
            while !stop.load(Ordering::Acquire) && i < 100_000 {
                let mut req = tonic::Request::new(reqs[i % reqs.len()].clone());
                req.set_timeout(CALL_DEADLINE);
                i += 1;
                match tokio::time::timeout(HANG_BOUND, c.plan(req)).await {
                    Err(_) => {
                        counts.hung.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(Ok(r)) => {
                        assert_eq!(r.into_inner().waypoints.len(), 6);
                        counts.ok.fetch_add(1, Ordering::Relaxed);
                        if signalled.load(Ordering::Acquire) {
                            counts.ok_after_signal.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Ok(Err(s)) if refused(&s) => {
                        counts.unavailable.fetch_add(1, Ordering::Relaxed);
                        *counts
                            .refusals
                            .lock()
                            .unwrap()
                            .entry(format!("{:?}: {}", s.code(), s.message()))
                            .or_default() += 1;
                        // Answered before the signal was even sent: refused while SERVING.
                        if !signalled.load(Ordering::Acquire) {
                            counts
                                .unavailable_before_signal
                                .fetch_add(1, Ordering::Relaxed);
                        }
                        // Refused: back off a little instead of spinning on reconnects.
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                    Ok(Err(s))
                        if signalled.load(Ordering::Acquire)
                            && s.code() == Code::Unknown
                            && s.message().contains("transport error") =>
                    {
                        counts.connection_closed.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(Err(s)) => {
                        let what = format!(
                            "task {task}: not served: {:?}: {} (signalled: {})",
                            s.code(),
                            s.message(),
                            signalled.load(Ordering::Acquire)
                        );
                        eprintln!("{what}");
                        counts.others.lock().unwrap().push(what);
                        counts.other.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
        }));
    }

    // Load for a while, then SIGTERM.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let ok_before = counts.ok.load(Ordering::Relaxed);
    assert!(ok_before > 0, "no request succeeded before the signal");
    // A health connection opened before the signal (it sees NOT_SERVING during the drain; a
    // new connection after the listener closed is refused).
    let health_ch = endpoint.connect_lazy();
    assert_eq!(
        health_status(health_ch.clone()).await.ok(),
        Some(ServingStatus::Serving as i32)
    );
    signalled.store(true, Ordering::Release);
    let t_sig = Instant::now();
    let st = Command::new("kill")
        .arg("-TERM")
        .arg(pid.to_string())
        .status()
        .unwrap();
    assert!(st.success(), "kill -TERM failed");

    // Health after the signal: never SERVING once it has changed, and changed soon.
    let mut serving_after = 0u32;
    let mut first_not_serving: Option<Duration> = None;
    let mut health_seen = Vec::new();
    let exit = loop {
        if let Some(st) = guard.child.try_wait().unwrap() {
            break Some(st);
        }
        if t_sig.elapsed() > Duration::from_secs(DRAIN_TIMEOUT_S + 5) {
            break None;
        }
        let h = health_status(health_ch.clone()).await;
        let label = match &h {
            Ok(s) if *s == ServingStatus::Serving as i32 => "SERVING",
            Ok(_) => "NOT_SERVING",
            Err(_) => "refused",
        };
        if label == "SERVING" {
            if first_not_serving.is_some() {
                serving_after += 1;
            }
        } else if first_not_serving.is_none() {
            first_not_serving = Some(t_sig.elapsed());
        }
        if health_seen.last() != Some(&label) {
            health_seen.push(label);
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    };
    let exit_after = t_sig.elapsed();
    // After exit: the connection is refused.
    let after_exit = health_status(endpoint.connect_lazy()).await;
    if first_not_serving.is_none() {
        first_not_serving = Some(exit_after);
    }
    // Let the clients observe the refusal, then stop them.
    tokio::time::sleep(Duration::from_millis(300)).await;
    stop.store(true, Ordering::Release);
    for t in tasks {
        tokio::time::timeout(HANG_BOUND + Duration::from_secs(5), t)
            .await
            .expect("client task finished")
            .expect("client task did not panic");
    }

    let c = |a: &AtomicU64| a.load(Ordering::Relaxed);
    println!(
        "drain: ok {} (before signal {}, finished after signal {}), refused {} (before signal \
         {}; {:?}), connection closed under a new call {}, accepted but not OK {}, hung {}; health after signal {:?} (first non-SERVING after {:.3} s); \
         exit {:?} after {:.3} s (bound {} s)",
        c(&counts.ok),
        ok_before,
        c(&counts.ok_after_signal),
        c(&counts.unavailable),
        c(&counts.unavailable_before_signal),
        counts.refusals.lock().unwrap(),
        c(&counts.connection_closed),
        c(&counts.other),
        c(&counts.hung),
        health_seen,
        first_not_serving.unwrap().as_secs_f64(),
        exit,
        exit_after.as_secs_f64(),
        DRAIN_TIMEOUT_S,
    );
    let log_text = guard.log_text();
    let exit = exit.unwrap_or_else(|| panic!("no exit within the drain bound; log:\n{log_text}"));
    assert!(exit.success(), "exit status {exit:?}; log:\n{log_text}");
    assert!(
        exit_after < Duration::from_secs(DRAIN_TIMEOUT_S + 2),
        "exit took {exit_after:?}"
    );
    assert_eq!(c(&counts.hung), 0, "calls hung");
    // A call whose connection closed under it after the signal was never answered by the
    // server: every plan the server logged reached its client as OK (a planned call lost on
    // a closing connection would make the server's count exceed the clients').
    let planned = log_text.matches("planned total_ms").count() as u64;
    assert!(
        planned <= c(&counts.ok),
        "the server planned {planned} calls, clients got {} OK ({} connections closed under a \
         call); log:\n{log_text}",
        c(&counts.ok),
        c(&counts.connection_closed)
    );
    assert_eq!(
        c(&counts.other),
        0,
        "accepted calls not answered OK: {:?}; log:\n{log_text}",
        counts.others.lock().unwrap()
    );
    assert_eq!(
        c(&counts.unavailable_before_signal),
        0,
        "UNAVAILABLE while SERVING"
    );
    assert_eq!(serving_after, 0, "SERVING again after NOT_SERVING");
    assert!(
        first_not_serving.unwrap() < Duration::from_secs(3),
        "health still SERVING {first_not_serving:?} after the signal"
    );
    assert!(
        after_exit.is_err(),
        "health answered after exit: {after_exit:?}"
    );
}
