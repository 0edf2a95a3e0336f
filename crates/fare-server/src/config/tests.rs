use super::*;
use clap::Parser;
use fare_episode::CameraLayout;

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    serve: ServeArgs,
}

#[test]
fn embedded_default_is_valid_and_has_the_documented_values() {
    let c = Config::embedded().unwrap();
    assert_eq!(c.server.bind, "127.0.0.1:50051".parse().unwrap());
    assert_eq!(c.model.source, ModelSource::Preset);
    assert_eq!(c.model.preset, "small");
    assert_eq!(c.progress.executed, BackendKind::Client);
    assert_eq!(c.progress.imagined, BackendKind::Goal);
    assert_eq!(c.keyframes_per_chunk(), 8);
    assert_eq!(c.model.run.actions_per_chunk(), 32);
    assert_eq!(c.cameras.views.len(), 3);
    assert_eq!(
        (c.cameras.views[1].height, c.cameras.views[1].width),
        (128, 160)
    );
    // The paper's defaults (§IV-B).
    let f = &c.fare;
    assert_eq!((f.epsilon_p, f.n_s, f.n_k), (0.03, 2, 3));
    assert_eq!((f.tau_a, f.tau_g, f.max_interventions), (1e-4, 0.002, 5));
    assert_eq!((f.r_min, f.tau_v), (2, 0.06));
    assert_eq!((f.lambda_c, f.lambda_m, f.tau_m), (2.0, 0.10, 0.01));
    assert!(!c.metrics.enabled);
    assert!(c.trace.dir().is_none());
}

#[test]
fn robotwin_file_layers_over_the_default() {
    let text = include_str!("../../../../config/lingbot-va-robotwin.toml");
    let c = Config::from_layers(Some(("robotwin", text)), &ServeArgs::default()).unwrap();
    assert_eq!(c.model.source, ModelSource::Dir);
    assert_eq!(c.model.device, "cuda:0");
    assert_eq!(c.progress.executed, BackendKind::Openai);
    assert_eq!(c.server.max_sessions, 4);
    // Inherited from the default.
    assert_eq!(c.server.bind.port(), 50051);
    assert_eq!(c.fare.tau_v, 0.06);
    assert_eq!(c.model.run.used_action_channel_ids.len(), 16);
}

#[test]
fn flags_beat_file_beat_default() {
    let file = "[server]\nmax_sessions = 3\nbind = \"127.0.0.1:7000\"\n[model]\nseed = 9\n";
    let args = Cli::try_parse_from(["x", "--port", "7100", "--model-seed", "11"])
        .unwrap()
        .serve;
    let c = Config::from_layers(Some(("f.toml", file)), &args).unwrap();
    assert_eq!(c.server.max_sessions, 3); // file over default (16)
    assert_eq!(c.server.bind, "127.0.0.1:7100".parse().unwrap()); // flag over file
    assert_eq!(c.model.seed, 11); // flag over file
    let c = Config::from_layers(Some(("f.toml", file)), &ServeArgs::default()).unwrap();
    assert_eq!(c.model.seed, 9);
    // model.dtype: f32 by default, bf16 from the file, f32 again from the flag.
    assert_eq!(c.model.dtype, fare_episode::Dtype::F32);
    let file = "[model]\ndtype = \"bf16\"\n";
    let c = Config::from_layers(Some(("f.toml", file)), &ServeArgs::default()).unwrap();
    assert_eq!(c.model.dtype, fare_episode::Dtype::Bf16);
    let args = Cli::try_parse_from(["x", "--dtype", "f32"]).unwrap().serve;
    let c = Config::from_layers(Some(("f.toml", file)), &args).unwrap();
    assert_eq!(c.model.dtype, fare_episode::Dtype::F32);
    assert!(Cli::try_parse_from(["x", "--dtype", "f16"]).is_err());
    let file = "[model]\ndtype = \"f16\"\n";
    let e = Config::from_layers(Some(("f.toml", file)), &ServeArgs::default()).unwrap_err();
    let e = e.to_string();
    assert!(e.contains("`f16`") && e.contains("`model.dtype`"), "{e}");
}

#[test]
fn progress_flags_point_both_roles_at_an_endpoint() {
    // What serving with a learned progress model needs, without a config file.
    let args = Cli::try_parse_from([
        "x",
        "--progress-executed",
        "openai",
        "--progress-imagined",
        "openai",
        "--progress-url",
        "http://127.0.0.1:8000/v1",
        "--progress-model",
        "fare-grm-sim",
    ])
    .unwrap()
    .serve;
    let c = Config::from_layers(None, &args).unwrap();
    assert_eq!(c.progress.executed, BackendKind::Openai);
    assert_eq!(c.progress.imagined, BackendKind::Openai);
    assert_eq!(c.progress.openai.base_url, "http://127.0.0.1:8000/v1");
    assert_eq!(c.progress.openai.model, "fare-grm-sim");
    // Without the flags, the embedded default's backends.
    let c = Config::from_layers(None, &ServeArgs::default()).unwrap();
    assert_eq!(c.progress.executed, BackendKind::Client);
    let e = Cli::try_parse_from(["x", "--progress-imagined", "client2"])
        .err()
        .expect("an unknown backend is refused")
        .to_string();
    assert!(
        e.contains("--progress-imagined") && e.contains("openai, goal, client or none"),
        "{e}"
    );
}

#[test]
fn bad_values_name_their_key() {
    let cases = [
        ("[server]\nmax_sessions = 0\n", "config key server.max_sessions: must be >= 1"),
        ("[model]\npreset = \"huge\"\n", "config key model.preset: unknown preset"),
        ("[model]\nsource = \"dir\"\n", "config key model.dir: must be set"),
        ("[model]\ndevice = \"tpu\"\n", "config key model.device: expected"),
        ("[progress]\nimagined = \"client\"\n", "config key progress.imagined:"),
        ("[fare]\nhypotheses = [\"prefix\"]\n", "config key fare.hypotheses: must contain"),
        ("[fare]\nepsilon_p = 2.0\n", "config key fare.epsilon_p: must be in [0, 1]"),
        ("[fare]\ntau_m = 0.0\n", "config key fare.tau_m: must be finite and > 0"),
        (
            "[actions]\narms = [{ name = \"l\", position = [0, 1, 2], quaternion = [3, 4, 5, 6], gripper = 2 }]\n",
            "config key actions.arms[0]: channel 2 is used twice",
        ),
        (
            "[cameras]\nviews = [{ name = \"a\", height = 0, width = 3 }]\n",
            "config key cameras.views[0]: size 0x3 must be positive",
        ),
    ];
    for (text, want) in cases {
        let e = Config::from_layers(Some(("f", text)), &ServeArgs::default())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with(want), "{text:?}: got {e:?}");
    }
    let e = Config::from_layers(
        Some(("f.toml", "[server]\nbnid = 1\n")),
        &ServeArgs::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("config f.toml:") && e.contains("bnid"), "{e}");
}

#[test]
fn tls_and_decode_keys() {
    let c = Config::embedded().unwrap();
    assert!(!c.server.tls.enabled());
    assert_eq!(
        c.server.decode.max_concurrent,
        DEFAULT_MAX_CONCURRENT_DECODES
    );
    let file = "[server.tls]\ncert = \"/etc/fare/cert.pem\"\nkey = \"/etc/fare/key.pem\"\n[server.decode]\nmax_concurrent = 5\n";
    let c = Config::from_layers(Some(("f", file)), &ServeArgs::default()).unwrap();
    assert!(c.server.tls.enabled());
    assert_eq!(c.server.tls.key, PathBuf::from("/etc/fare/key.pem"));
    assert_eq!(c.server.decode.max_concurrent, 5);
    let args = Cli::try_parse_from(["x", "--tls-cert", "/a.pem", "--tls-key", "/b.pem"])
        .unwrap()
        .serve;
    let c = Config::from_layers(Some(("f", file)), &args).unwrap();
    assert_eq!(c.server.tls.cert, PathBuf::from("/a.pem"));
    assert_eq!(c.server.tls.key, PathBuf::from("/b.pem"));
    for (text, want) in [
        (
            "[server.tls]\ncert = \"/c.pem\"\n",
            "config key server.tls.key: must be set",
        ),
        (
            "[server.tls]\nkey = \"/k.pem\"\n",
            "config key server.tls.cert: must be set",
        ),
        (
            "[server.decode]\nmax_concurrent = 0\n",
            "config key server.decode.max_concurrent: must be >= 1",
        ),
    ] {
        let e = Config::from_layers(Some(("f", text)), &ServeArgs::default())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with(want), "{text:?}: got {e:?}");
    }
    let e = Config::from_layers(
        Some(("f", "[server.tls]\ncrt = \"/c.pem\"\n")),
        &ServeArgs::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("crt"), "{e}");
}

#[test]
fn the_embedded_fare_section_is_the_papers_setting() {
    // `[fare]` of config/default.toml and fare-controller's FareSettings::default() are the
    // same values (the overrides themselves are tested in fare-controller's settings).
    assert_eq!(
        Config::embedded().unwrap().fare,
        fare_controller::settings::FareSettings::default()
    );
}

#[test]
fn robotwin_layout_tiles_the_latent_canvas() {
    let cfg = Config::embedded().unwrap();
    match camera_layout(&cfg).unwrap() {
        CameraLayout::RobotwinTShape {
            cameras,
            height,
            width,
        } => {
            assert_eq!(cameras[0], "cam_high");
            assert_eq!((height, width), (256, 320));
        }
        other => panic!("{other:?}"),
    }
    let mut bad = cfg.clone();
    bad.model.run.lat_h = 25;
    assert!(camera_layout(&bad)
        .unwrap_err()
        .to_string()
        .starts_with("config key model.run.lat_h:"));
    bad = cfg.clone();
    bad.cameras.views.pop();
    assert!(camera_layout(&bad)
        .unwrap_err()
        .to_string()
        .starts_with("config key cameras.views:"));
    bad = cfg;
    bad.cameras.layout = "side_by_side".into();
    bad.model.run.lat_w = 20;
    assert!(camera_layout(&bad)
        .unwrap_err()
        .to_string()
        .starts_with("config key model.run.lat_w:"));
}

#[test]
fn model_run_is_fare_wams_run_config_and_names_its_keys() {
    let cfg = Config::embedded().unwrap();
    assert_eq!(cfg.model.run, fare_episode::Preset::Small.run_config());
    let layered = |text: &str| {
        Config::from_layers(Some(("t.toml", text)), &ServeArgs::default())
            .unwrap_err()
            .to_string()
    };
    let e = layered("[model.run]\nattn_windw = 3\n");
    assert!(
        e.contains("attn_windw") && e.contains("in `model.run`"),
        "{e}"
    );
    let e = layered("[model.run]\nvideo_steps = 0\n");
    assert!(e.starts_with("config key model.run.video_steps:"), "{e}");
    let e = layered("[model.run]\nvideo_shift = -1.0\n");
    assert!(e.starts_with("config key model.run.video_shift:"), "{e}");
    let e = layered("[model.run]\nused_action_channel_ids = [0, 1, 2, 3, 4, 5, 6, 28, 7, 8, 9, 10, 11, 12, 13, 13]\n");
    assert!(
        e.starts_with("config key model.run.used_action_channel_ids[15]:"),
        "{e}"
    );
}

#[test]
fn progress_tables_are_fare_progress_types_and_name_their_keys() {
    let layered = |text: &str| Config::from_layers(Some(("t.toml", text)), &ServeArgs::default());
    let cfg = layered("[progress.openai]\nmax_retries = 5\n[progress.goal]\nwidth = 80\n").unwrap();
    assert_eq!(cfg.progress.openai.max_retries, 5);
    assert_eq!(cfg.progress.goal.width, 80);
    let embedded = Config::embedded().unwrap();
    assert_eq!(cfg.progress.goal.height, embedded.progress.goal.height);
    let e = layered("[progress.goal]\nwidht = 80\n")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("widht") && e.contains("in `progress.goal`"),
        "{e}"
    );
    let e = layered("[progress.openai]\ntemprature = 0.5\n")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("temprature") && e.contains("in `progress.openai`"),
        "{e}"
    );
}

#[test]
fn clients_see_the_checkpoint_folder_by_name_only() {
    let args = ServeArgs {
        model_dir: Some("/srv/private/checkpoints/bench-v3".into()),
        ..ServeArgs::default()
    };
    let mut c = Config::embedded().unwrap();
    args.apply(&mut c);
    assert_eq!(c.model.source_label(), "dir:bench-v3");
    assert_eq!(
        c.model.source_detail(),
        "dir:/srv/private/checkpoints/bench-v3"
    );
    c.model.source = ModelSource::Preset;
    assert_eq!(c.model.source_label(), format!("preset:{}", c.model.preset));
}

/// The configuration reference stays true: every leaf key of `config/default.toml` (dotted,
/// nested tables included; an array, of tables too, is one key) appears in backticks in
/// `docs/guide/configuration.md`.
#[test]
fn configuration_reference_names_every_default_key() {
    const REFERENCE: &str = include_str!("../../../../docs/guide/configuration.md");
    fn leaves(prefix: &str, value: &toml::Value, out: &mut Vec<String>) {
        match value {
            toml::Value::Table(table) => {
                for (key, v) in table {
                    let dotted = if prefix.is_empty() {
                        key.clone()
                    } else {
                        format!("{prefix}.{key}")
                    };
                    leaves(&dotted, v, out);
                }
            }
            _ => out.push(prefix.to_owned()),
        }
    }
    let default: toml::Value = toml::from_str(crate::config::DEFAULT_TOML).unwrap();
    let mut keys = Vec::new();
    leaves("", &default, &mut keys);
    assert!(keys.len() > 50, "too few keys found: {keys:?}");
    let missing: Vec<&String> = keys
        .iter()
        .filter(|k| !REFERENCE.contains(&format!("`{k}`")))
        .collect();
    assert!(
        missing.is_empty(),
        "docs/guide/configuration.md does not name these keys of config/default.toml \
         (write each as `section.key`): {missing:?}"
    );
}
