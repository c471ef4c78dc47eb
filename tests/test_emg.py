import gymnasium as gym
import numpy as np
import pytest
import scipy.io
from scipy import signal

from pam_envs import EMGProcessing, EMGReference
from pam_envs.emg import EMG_RATE, POOL_SECONDS, process, simulate_activation, simulate_emg
from pam_envs.evaluation.plots import plot_emg_chain
from pam_envs.recordings import SAMPLE_RECORDING, load_recording
from pam_envs.signals import make_reference

MEAN_ABS = np.sqrt(2 / np.pi)  # envelope of unit-variance EMG at full activation


@pytest.fixture(scope="module")
def simulated():
    rng = np.random.default_rng(0)
    activation = simulate_activation(30.0, EMG_RATE, rng)
    return activation, simulate_emg(activation, EMG_RATE, rng)


def test_offline_envelope_recovers_the_activation(simulated):
    activation, emg = simulated
    envelope = process(emg, EMG_RATE, causal=False)["envelope"] / MEAN_ABS
    correlation = np.corrcoef(envelope, activation)[0, 1]
    assert correlation >= 0.95, correlation


def test_causal_envelope_lags_by_the_low_pass_group_delay(simulated):
    activation, emg = simulated
    envelope = process(emg, EMG_RATE, causal=True)["envelope"]
    lags = np.arange(0, 400)  # 0-200 ms
    correlations = [np.corrcoef(envelope[lag:], activation[: activation.size - lag])[0, 1] for lag in lags]
    measured = lags[int(np.argmax(correlations))] / EMG_RATE
    b, a = signal.butter(2, 4.0, fs=EMG_RATE)
    _, delay = signal.group_delay((b, a), w=[0.01], fs=EMG_RATE)  # at DC
    theoretical = delay[0] / EMG_RATE
    assert theoretical == pytest.approx(np.sqrt(2) / (2 * np.pi * 4.0), rel=1e-3), "a 2nd-order Butterworth at DC: 56.3 ms"
    assert measured == pytest.approx(theoretical, abs=0.015), f"lag {measured * 1e3:.1f} ms"


def test_notch_removes_the_mains_line_by_30_db():
    t = np.arange(int(10 * EMG_RATE)) / EMG_RATE
    mains = np.sin(2 * np.pi * 50.0 * t)
    power = {}
    for notch in (50.0, None):
        filtered = process(mains, EMG_RATE, EMGProcessing(notch=notch), causal=True)["filtered"][int(EMG_RATE) :]
        freqs, psd = signal.welch(filtered, fs=EMG_RATE, nperseg=4096)
        power[notch] = psd[np.argmin(np.abs(freqs - 50.0))]
    drop = 10 * np.log10(power[None] / power[50.0])
    assert drop >= 30.0, f"{drop:.1f} dB"


def spec_of(env_id, **options):
    env = gym.make(env_id, **options).unwrapped
    return env, env.reference_spec()


SOURCES = {"simulated": lambda: EMGReference(), "sample file": lambda: EMGReference.from_file(SAMPLE_RECORDING)}


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
@pytest.mark.parametrize("source", SOURCES)
def test_reference_stays_in_range_and_rate_limit_and_is_seeded(env_id, source):
    _, spec = spec_of(env_id, duration=5.0)
    generator = SOURCES[source]()
    first = generator.generate(spec, np.random.default_rng(1))
    again = generator.generate(spec, np.random.default_rng(1))
    other = generator.generate(spec, np.random.default_rng(2))
    assert first.shape == (spec.n_samples, 1)
    assert first.min() >= spec.low[0] and first.max() <= spec.high[0]
    rates = np.abs(np.diff(np.concatenate([spec.start, first[:, 0]]))) / spec.dt
    assert rates.max() <= spec.max_rate[0] * (1 + 1e-9), rates.max()
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)
    assert np.ptp(first) > 0.2 * (spec.high[0] - spec.low[0]), "the reference must move"


def test_dc_motor_reference_is_signed_from_the_agonist_antagonist_pair():
    _, spec = spec_of("DCMotor-v0", duration=20.0)
    reference = EMGReference().generate(spec, np.random.default_rng(3))
    assert reference.min() < -10 and reference.max() > 10


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_envs_default_to_the_emg_reference(env_id):
    assert isinstance(gym.make(env_id).unwrapped.reference, EMGReference)


def ninapro(path, emg, **extra):
    scipy.io.savemat(path, {"emg": emg, "stimulus": np.zeros((len(emg), 1)), "restimulus": np.zeros((len(emg), 1)), **extra})
    return path


def test_a_ninapro_mat_file_loads_and_drives_an_env(tmp_path):
    rng = np.random.default_rng(4)
    activation = np.column_stack([simulate_activation(14.0, EMG_RATE, rng) for _ in range(3)])
    path = ninapro(tmp_path / "S1_A1_E1.mat", simulate_emg(activation, EMG_RATE, rng), frequency=EMG_RATE)
    recording = load_recording(path, channels=[2, 0])
    assert recording.rate == EMG_RATE and recording.emg.shape == (activation.shape[0], 2) and not recording.enveloped
    env = gym.make("PAM-v0", reference=EMGReference(source=recording))
    env.reset(seed=0)
    references = [env.step(np.zeros(1, dtype=np.float32))[4]["reference"][0] for _ in range(500)]
    assert np.ptp(references) > 0.005


def test_an_enveloped_100_hz_recording_skips_the_band_pass(tmp_path):
    rng = np.random.default_rng(5)
    envelope = np.column_stack([simulate_activation(15.0, 100.0, rng) for _ in range(2)])
    path = ninapro(tmp_path / "db1.mat", envelope)
    recording = load_recording(path, rate=100.0)
    assert recording.enveloped
    _, spec = spec_of("DCMotor-v0", duration=5.0)
    chain = EMGReference(source=recording).chain(spec, np.random.default_rng(0))
    np.testing.assert_array_equal(chain.filtered, chain.raw)


@pytest.mark.parametrize("suffix", [".csv", ".npy"])
def test_csv_and_npy_recordings_load(tmp_path, suffix):
    emg = np.random.default_rng(6).standard_normal((5000, 2))
    path = tmp_path / f"emg{suffix}"
    if suffix == ".csv":
        np.savetxt(path, emg, delimiter=",", header="ch0,ch1", comments="")
    else:
        np.save(path, emg)
    recording = load_recording(path, rate=2000.0)
    np.testing.assert_allclose(recording.emg, emg, rtol=1e-12)


def test_the_shipped_sample_is_a_ninapro_file():
    recording = load_recording(SAMPLE_RECORDING)
    assert recording.rate == 2000.0 and recording.emg.shape[1] == 2 and recording.duration >= 12.0
    assert recording.stimulus is not None and set(np.unique(recording.stimulus)) <= {0, 1}


@pytest.mark.parametrize(
    "build, message",
    [
        (
            lambda p: load_recording(ninapro(p / "a.mat", np.zeros((10, 1))) and _rename(p / "a.mat", "data"), rate=2000.0),
            r"a.mat has no key 'emg': a NinaPro-style .mat needs 'emg' \(samples x channels\).*found \['data'\]",
        ),
        (lambda p: load_recording(ninapro(p / "b.mat", np.zeros((0, 2))), rate=2000.0), r"EMG in b.mat is empty"),
        (
            lambda p: load_recording(ninapro(p / "c.mat", np.array([[0.1], [np.nan], [0.2]])), rate=2000.0),
            r"EMG in c.mat has a NaN or infinite sample at \(sample, channel\) = \(1, 0\)",
        ),
        (
            lambda p: load_recording(p / "d.txt", rate=2000.0),
            r"unknown EMG file extension '.txt' of d.txt; expected .mat \(NinaPro layout\), .csv or .npy",
        ),
        (
            lambda p: load_recording(ninapro(p / "e.mat", np.zeros((10, 1)))),
            r"the sampling rate of e.mat is unknown: give it with `rate=` \[Hz\]",
        ),
        (
            lambda p: load_recording(ninapro(p / "f.mat", np.zeros((10, 2))), rate=2000.0, channels=[5]),
            r"f.mat has 2 channel\(s\), numbered 0-1; channel\(s\) \[5\] do not exist: give `channels=\[k\]`",
        ),
    ],
)
def test_bad_recordings_raise_saying_what_is_expected(tmp_path, build, message):
    with pytest.raises(ValueError, match=message):
        build(tmp_path)


def _rename(path, key):
    data = scipy.io.loadmat(path)
    scipy.io.savemat(path, {key: data["emg"]})
    return path


def test_a_recording_shorter_than_an_episode_is_rejected(tmp_path):
    path = ninapro(tmp_path / "short.mat", np.random.default_rng(0).standard_normal((4000, 1)), frequency=2000.0)
    env = gym.make("PAM-v0", reference=EMGReference.from_file(path))
    with pytest.raises(ValueError, match=r"EMG recording short.mat lasts 2 s, shorter than one episode \(10 s plus 1 s warm-up"):
        env.reset(seed=0)


def test_report_source_is_three_sinc_bursts_in_range():
    _, spec = spec_of("PAM-v0", params="report")
    chain = EMGReference(source="report").chain(spec, np.random.default_rng(0))
    assert chain.reference.min() >= -1 and chain.reference.max() <= 1
    peaks, _ = signal.find_peaks(np.abs(chain.true_activation[:, 0]), height=0.5)
    assert len(peaks) == 3


def test_chain_figure_has_the_four_stages():
    _, spec = spec_of("DCMotor-v0")
    figure = plot_emg_chain(EMGReference().chain(spec, np.random.default_rng(0)), units="rad/s")
    assert [ax.get_ylabel() for ax in figure.axes] == [
        "raw EMG [mV]",
        "band-passed [mV]",
        "activation [0-1]",
        "reference [rad/s]",
    ]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(band=(450.0, 20.0)), r"EMGProcessing.band must satisfy 0 < low < high \[Hz\], got \(450.0, 20.0\)"),
        (dict(notch=-50.0), r"EMGProcessing.notch must be a positive frequency"),
        (dict(delay=-0.1), r"EMGProcessing.delay must be >= 0 \[s\], got -0.1"),
    ],
)
def test_bad_processing_settings_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EMGProcessing(**kwargs)


def test_unknown_source_raises():
    with pytest.raises(ValueError, match=r"EMGReference source must be 'simulated', 'report' or an EMGRecording, got 'ninapro'"):
        EMGReference(source="ninapro")


def test_unreadable_recordings_name_their_file(tmp_path):
    data = SAMPLE_RECORDING.read_bytes()
    (tmp_path / "cut.mat").write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match=r"cannot read the EMG recording .*cut.mat \(OSError"):
        load_recording(tmp_path / "cut.mat")
    np.save(tmp_path / "x.npy", np.ones((1000, 2)))
    (tmp_path / "cut.npy").write_bytes((tmp_path / "x.npy").read_bytes()[:1000])
    with pytest.raises(ValueError, match=r"cannot read the EMG recording .*cut.npy as a .npy array"):
        load_recording(tmp_path / "cut.npy", rate=2000.0)
    (tmp_path / "words.csv").write_text("a,b\nc,d\n")
    with pytest.raises(ValueError, match=r"cannot read the EMG recording .*words.csv as comma-separated numbers"):
        load_recording(tmp_path / "words.csv", rate=2000.0)
    with pytest.raises(FileNotFoundError, match=r"no EMG recording at .*absent.mat"):
        load_recording(tmp_path / "absent.mat")


def test_a_flat_channel_and_an_unchosen_channel_are_refused(tmp_path):
    rng = np.random.default_rng(7)
    emg = rng.standard_normal((30000, 3))
    emg[:, 1] = 0.0  # an unplugged electrode: its reference was NaN
    with pytest.raises(ValueError, match=r"EMG in flat.mat is constant in channel\(s\) \[1\]"):
        load_recording(ninapro(tmp_path / "flat.mat", emg), rate=2000.0)
    many = load_recording(ninapro(tmp_path / "many.mat", rng.standard_normal((30000, 12))), rate=2000.0)
    # Twelve channels and none chosen: the reference silently took column 0.
    with pytest.raises(ValueError, match=r"many.mat has 12 channels; the reference uses one .*`channels=\[k\]`"):
        EMGReference(source=many)
    chosen = load_recording(tmp_path / "many.mat", rate=2000.0, channels=[7])
    env = gym.make("PAM-v0", reference=EMGReference(source=chosen))
    env.reset(seed=0)
    assert np.isfinite(env.step(np.zeros(1, dtype=np.float32))[4]["reference"]).all()


@pytest.mark.parametrize("env_id", ["DCMotor-v0", "PAM-v0"])
def test_a_pooled_episode_is_the_chain_the_figure_draws_and_its_own_segment(env_id):
    # generate() skips the display stages; chain() has them; both draw the same segment from the same stream.
    core = gym.make(env_id).unwrapped
    spec = core.reference_spec()
    reference = EMGReference(pool=POOL_SECONDS)
    chain = reference.chain(spec, np.random.default_rng(5))
    np.testing.assert_array_equal(reference.generate(spec, np.random.default_rng(5)), chain.reference)
    assert chain.raw.shape[0] == round(spec.duration * EMG_RATE) + 1 and "of a 300 s pool" in chain.source
    # Starts at the env's start value and respects its rate limit; another seed, another segment.
    assert chain.reference[0, 0] == pytest.approx(float(spec.start[0]), abs=float(spec.max_rate[0] * spec.dt) * 1.0001)
    assert np.abs(np.diff(chain.reference[:, 0])).max() <= spec.max_rate[0] * spec.dt * (1 + 1e-9)
    assert not np.array_equal(reference.generate(spec, np.random.default_rng(6)), chain.reference)
    # The envelope tracks the pool's true activation as the unpooled chain does.
    assert np.corrcoef(chain.activation[:, 0], chain.true_activation[:, 0])[0, 1] > 0.8


def test_the_pool_is_the_same_in_every_process_and_pool_none_simulates_afresh():
    assert EMGReference().pool == POOL_SECONDS, "the default draws from the pool"
    assert make_reference("emg-fresh").pool is None and make_reference("emg").pool == POOL_SECONDS
    import subprocess
    import sys

    spec = gym.make("PAM-v0").unwrapped.reference_spec()
    here = EMGReference(pool=300.0).generate(spec, np.random.default_rng(1))
    code = (
        "import numpy as np, gymnasium as gym, pam_envs; from pam_envs import EMGReference; "
        "s = gym.make('PAM-v0').unwrapped.reference_spec(); "
        "print(repr(float(EMGReference(pool=300.0).generate(s, np.random.default_rng(1)).sum())))"
    )
    there = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert there == float(here.sum())
    fresh = EMGReference(pool=None).generate(spec, np.random.default_rng(1))
    assert fresh.shape == here.shape and not np.array_equal(fresh, here)
    with pytest.raises(ValueError, match=r"EMGReference pool of 5 s is shorter than one episode"):
        EMGReference(pool=5.0).generate(spec, np.random.default_rng(1))


def test_the_recorded_biceps_emg_is_the_file_its_provenance_names_and_the_chain_reads_it():
    import hashlib
    import re

    from pam_envs.emg import process
    from pam_envs.recordings import RECORDED_EMG

    recording = load_recording(RECORDED_EMG)
    assert (recording.emg.shape, recording.rate, recording.enveloped) == ((126_900, 1), 1000.0, False)
    # The README's provenance quotes the source's SHA-256, which the conversion stored beside the samples.
    readme = (RECORDED_EMG.parent / "README.md").read_text()
    stored = str(np.squeeze(scipy.io.loadmat(RECORDED_EMG)["source_sha256"]))
    assert re.search(r"\b[0-9a-f]{64}\b", readme).group(0) == stored
    assert "MIT License" in readme and "Copyright (c) 2018 opensignalstool developers and PLUX Wireless Biosignals" in readme
    assert hashlib.sha256(RECORDED_EMG.read_bytes()).hexdigest() != stored  # the .mat is the conversion, not the source
    # Millivolts within the ADC's +-1.5 mV; the last 5 s are rest: the envelope there is a hundredth of the cycles'.
    assert np.max(np.abs(recording.emg)) <= 1.5
    envelope = process(recording.emg[:, 0], recording.rate, causal=True)["envelope"]
    assert envelope[-5000:].mean() < 0.02 * envelope[:120_000].mean()
    # Through the chain into an env: each seed a different segment, within the reference range.
    reference = EMGReference.from_file(RECORDED_EMG)
    env = gym.make("PAM-v0", reference=reference).unwrapped
    drawn = []
    for seed in (0, 1):
        env.reset(seed=seed)
        drawn.append(np.asarray(env._reference)[:, 0].copy())
    low, high = env.reference_range
    assert all(low[0] - 1e-12 <= r.min() and r.max() <= high[0] + 1e-12 for r in drawn)
    assert np.ptp(drawn[0]) > 0.5 * (high[0] - low[0]) and not np.allclose(drawn[0], drawn[1])
