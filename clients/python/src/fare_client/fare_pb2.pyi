from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ImageEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    IMAGE_ENCODING_UNSPECIFIED: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_RGB8: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_JPEG: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_PNG: _ClassVar[ImageEncoding]

class Hypothesis(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    HYPOTHESIS_UNSPECIFIED: _ClassVar[Hypothesis]
    HYPOTHESIS_CONTINUE: _ClassVar[Hypothesis]
    HYPOTHESIS_PREFIX: _ClassVar[Hypothesis]
    HYPOTHESIS_RESET: _ClassVar[Hypothesis]

class CounterPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    COUNTER_POLICY_UNSPECIFIED: _ClassVar[CounterPolicy]
    COUNTER_POLICY_RESET: _ClassVar[CounterPolicy]
    COUNTER_POLICY_KEEP: _ClassVar[CounterPolicy]

class PeakPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PEAK_POLICY_UNSPECIFIED: _ClassVar[PeakPolicy]
    PEAK_POLICY_RESET_TO_CURRENT: _ClassVar[PeakPolicy]
    PEAK_POLICY_KEEP: _ClassVar[PeakPolicy]

class PrefixProgressPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PREFIX_PROGRESS_UNSPECIFIED: _ClassVar[PrefixProgressPolicy]
    PREFIX_PROGRESS_KEEP: _ClassVar[PrefixProgressPolicy]
    PREFIX_PROGRESS_ROLL_BACK_TO_ANCHOR: _ClassVar[PrefixProgressPolicy]

class ResetProgressPolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RESET_PROGRESS_UNSPECIFIED: _ClassVar[ResetProgressPolicy]
    RESET_PROGRESS_KEEP: _ClassVar[ResetProgressPolicy]
    RESET_PROGRESS_ZERO: _ClassVar[ResetProgressPolicy]

class DisplacementMeasure(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DISPLACEMENT_MEASURE_UNSPECIFIED: _ClassVar[DisplacementMeasure]
    DISPLACEMENT_MEASURE_MAX_EXCURSION: _ClassVar[DisplacementMeasure]
    DISPLACEMENT_MEASURE_NET: _ClassVar[DisplacementMeasure]
    DISPLACEMENT_MEASURE_PATH_LENGTH: _ClassVar[DisplacementMeasure]

class GripperMeasure(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    GRIPPER_MEASURE_UNSPECIFIED: _ClassVar[GripperMeasure]
    GRIPPER_MEASURE_RANGE: _ClassVar[GripperMeasure]
    GRIPPER_MEASURE_NET: _ClassVar[GripperMeasure]
    GRIPPER_MEASURE_TOTAL_VARIATION: _ClassVar[GripperMeasure]

class TriggerReason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TRIGGER_REASON_NONE: _ClassVar[TriggerReason]
    TRIGGER_REASON_STAGNATION: _ClassVar[TriggerReason]
    TRIGGER_REASON_PEAK_STALL: _ClassVar[TriggerReason]
    TRIGGER_REASON_BOTH: _ClassVar[TriggerReason]
    TRIGGER_REASON_ALWAYS: _ClassVar[TriggerReason]

class SkipReason(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SKIP_REASON_UNSPECIFIED: _ClassVar[SkipReason]
    SKIP_REASON_NO_VALID_PROGRESS: _ClassVar[SkipReason]
    SKIP_REASON_BUDGET_SPENT: _ClassVar[SkipReason]
    SKIP_REASON_INADMISSIBLE: _ClassVar[SkipReason]
    SKIP_REASON_DISABLED: _ClassVar[SkipReason]
    SKIP_REASON_FIRST_OBSERVATION: _ClassVar[SkipReason]
    SKIP_REASON_COOLDOWN: _ClassVar[SkipReason]

class CandidateStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CANDIDATE_STATUS_UNSPECIFIED: _ClassVar[CandidateStatus]
    CANDIDATE_STATUS_CHOSEN: _ClassVar[CandidateStatus]
    CANDIDATE_STATUS_OUTRANKED: _ClassVar[CandidateStatus]
    CANDIDATE_STATUS_NO_PROGRESS_BOUNDARY: _ClassVar[CandidateStatus]
    CANDIDATE_STATUS_AFTER_PROGRESS_BOUNDARY: _ClassVar[CandidateStatus]
    CANDIDATE_STATUS_TOO_RECENT: _ClassVar[CandidateStatus]
    CANDIDATE_STATUS_TOO_DISSIMILAR: _ClassVar[CandidateStatus]

class TermStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TERM_STATUS_UNSPECIFIED: _ClassVar[TermStatus]
    TERM_STATUS_ACTIVE: _ClassVar[TermStatus]
    TERM_STATUS_DISABLED: _ClassVar[TermStatus]
    TERM_STATUS_UNAVAILABLE: _ClassVar[TermStatus]

class ChoiceBasis(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CHOICE_BASIS_UNSPECIFIED: _ClassVar[ChoiceBasis]
    CHOICE_BASIS_NOMINAL: _ClassVar[ChoiceBasis]
    CHOICE_BASIS_VERIFIED: _ClassVar[ChoiceBasis]
    CHOICE_BASIS_ONLY_CANDIDATE: _ClassVar[ChoiceBasis]
    CHOICE_BASIS_UNVERIFIED: _ClassVar[ChoiceBasis]
IMAGE_ENCODING_UNSPECIFIED: ImageEncoding
IMAGE_ENCODING_RGB8: ImageEncoding
IMAGE_ENCODING_JPEG: ImageEncoding
IMAGE_ENCODING_PNG: ImageEncoding
HYPOTHESIS_UNSPECIFIED: Hypothesis
HYPOTHESIS_CONTINUE: Hypothesis
HYPOTHESIS_PREFIX: Hypothesis
HYPOTHESIS_RESET: Hypothesis
COUNTER_POLICY_UNSPECIFIED: CounterPolicy
COUNTER_POLICY_RESET: CounterPolicy
COUNTER_POLICY_KEEP: CounterPolicy
PEAK_POLICY_UNSPECIFIED: PeakPolicy
PEAK_POLICY_RESET_TO_CURRENT: PeakPolicy
PEAK_POLICY_KEEP: PeakPolicy
PREFIX_PROGRESS_UNSPECIFIED: PrefixProgressPolicy
PREFIX_PROGRESS_KEEP: PrefixProgressPolicy
PREFIX_PROGRESS_ROLL_BACK_TO_ANCHOR: PrefixProgressPolicy
RESET_PROGRESS_UNSPECIFIED: ResetProgressPolicy
RESET_PROGRESS_KEEP: ResetProgressPolicy
RESET_PROGRESS_ZERO: ResetProgressPolicy
DISPLACEMENT_MEASURE_UNSPECIFIED: DisplacementMeasure
DISPLACEMENT_MEASURE_MAX_EXCURSION: DisplacementMeasure
DISPLACEMENT_MEASURE_NET: DisplacementMeasure
DISPLACEMENT_MEASURE_PATH_LENGTH: DisplacementMeasure
GRIPPER_MEASURE_UNSPECIFIED: GripperMeasure
GRIPPER_MEASURE_RANGE: GripperMeasure
GRIPPER_MEASURE_NET: GripperMeasure
GRIPPER_MEASURE_TOTAL_VARIATION: GripperMeasure
TRIGGER_REASON_NONE: TriggerReason
TRIGGER_REASON_STAGNATION: TriggerReason
TRIGGER_REASON_PEAK_STALL: TriggerReason
TRIGGER_REASON_BOTH: TriggerReason
TRIGGER_REASON_ALWAYS: TriggerReason
SKIP_REASON_UNSPECIFIED: SkipReason
SKIP_REASON_NO_VALID_PROGRESS: SkipReason
SKIP_REASON_BUDGET_SPENT: SkipReason
SKIP_REASON_INADMISSIBLE: SkipReason
SKIP_REASON_DISABLED: SkipReason
SKIP_REASON_FIRST_OBSERVATION: SkipReason
SKIP_REASON_COOLDOWN: SkipReason
CANDIDATE_STATUS_UNSPECIFIED: CandidateStatus
CANDIDATE_STATUS_CHOSEN: CandidateStatus
CANDIDATE_STATUS_OUTRANKED: CandidateStatus
CANDIDATE_STATUS_NO_PROGRESS_BOUNDARY: CandidateStatus
CANDIDATE_STATUS_AFTER_PROGRESS_BOUNDARY: CandidateStatus
CANDIDATE_STATUS_TOO_RECENT: CandidateStatus
CANDIDATE_STATUS_TOO_DISSIMILAR: CandidateStatus
TERM_STATUS_UNSPECIFIED: TermStatus
TERM_STATUS_ACTIVE: TermStatus
TERM_STATUS_DISABLED: TermStatus
TERM_STATUS_UNAVAILABLE: TermStatus
CHOICE_BASIS_UNSPECIFIED: ChoiceBasis
CHOICE_BASIS_NOMINAL: ChoiceBasis
CHOICE_BASIS_VERIFIED: ChoiceBasis
CHOICE_BASIS_ONLY_CANDIDATE: ChoiceBasis
CHOICE_BASIS_UNVERIFIED: ChoiceBasis

class Image(_message.Message):
    __slots__ = ("width", "height", "encoding", "data")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    encoding: ImageEncoding
    data: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., encoding: _Optional[_Union[ImageEncoding, str]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Keyframe(_message.Message):
    __slots__ = ("views", "capture_time_s")
    VIEWS_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIME_S_FIELD_NUMBER: _ClassVar[int]
    views: _containers.RepeatedCompositeFieldContainer[Image]
    capture_time_s: float
    def __init__(self, views: _Optional[_Iterable[_Union[Image, _Mapping]]] = ..., capture_time_s: _Optional[float] = ...) -> None: ...

class ActionChunk(_message.Message):
    __slots__ = ("data", "steps", "channels")
    DATA_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    data: _containers.RepeatedScalarFieldContainer[float]
    steps: int
    channels: int
    def __init__(self, data: _Optional[_Iterable[float]] = ..., steps: _Optional[int] = ..., channels: _Optional[int] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("keyframes", "executed_actions", "client_progress", "expected_chunk_index", "robot_state")
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    CLIENT_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    EXPECTED_CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    ROBOT_STATE_FIELD_NUMBER: _ClassVar[int]
    keyframes: _containers.RepeatedCompositeFieldContainer[Keyframe]
    executed_actions: ActionChunk
    client_progress: float
    expected_chunk_index: int
    robot_state: ActionChunk
    def __init__(self, keyframes: _Optional[_Iterable[_Union[Keyframe, _Mapping]]] = ..., executed_actions: _Optional[_Union[ActionChunk, _Mapping]] = ..., client_progress: _Optional[float] = ..., expected_chunk_index: _Optional[int] = ..., robot_state: _Optional[_Union[ActionChunk, _Mapping]] = ...) -> None: ...

class GetServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class CameraInfo(_message.Message):
    __slots__ = ("name", "height", "width")
    NAME_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    name: str
    height: int
    width: int
    def __init__(self, name: _Optional[str] = ..., height: _Optional[int] = ..., width: _Optional[int] = ...) -> None: ...

class ActionChannel(_message.Message):
    __slots__ = ("name", "arm", "kind")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ARM_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    name: str
    arm: str
    kind: str
    def __init__(self, name: _Optional[str] = ..., arm: _Optional[str] = ..., kind: _Optional[str] = ...) -> None: ...

class ActionLayout(_message.Message):
    __slots__ = ("channels", "frame")
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    channels: _containers.RepeatedCompositeFieldContainer[ActionChannel]
    frame: str
    def __init__(self, channels: _Optional[_Iterable[_Union[ActionChannel, _Mapping]]] = ..., frame: _Optional[str] = ...) -> None: ...

class ChunkLayout(_message.Message):
    __slots__ = ("frame_chunk_size", "action_per_frame", "actions_per_chunk", "keyframes_per_chunk", "keyframes_after_pinned_chunk", "pinned_action_steps")
    FRAME_CHUNK_SIZE_FIELD_NUMBER: _ClassVar[int]
    ACTION_PER_FRAME_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_PER_CHUNK_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_PER_CHUNK_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_AFTER_PINNED_CHUNK_FIELD_NUMBER: _ClassVar[int]
    PINNED_ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    frame_chunk_size: int
    action_per_frame: int
    actions_per_chunk: int
    keyframes_per_chunk: int
    keyframes_after_pinned_chunk: int
    pinned_action_steps: int
    def __init__(self, frame_chunk_size: _Optional[int] = ..., action_per_frame: _Optional[int] = ..., actions_per_chunk: _Optional[int] = ..., keyframes_per_chunk: _Optional[int] = ..., keyframes_after_pinned_chunk: _Optional[int] = ..., pinned_action_steps: _Optional[int] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("source", "family", "layers", "width", "heads", "video_steps", "action_steps", "guidance", "device", "ready", "attn_window", "text_len", "kv_bytes_per_chunk", "temporal_compression", "latent_height", "latent_width")
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    FAMILY_FIELD_NUMBER: _ClassVar[int]
    LAYERS_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEADS_FIELD_NUMBER: _ClassVar[int]
    VIDEO_STEPS_FIELD_NUMBER: _ClassVar[int]
    ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    GUIDANCE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    READY_FIELD_NUMBER: _ClassVar[int]
    ATTN_WINDOW_FIELD_NUMBER: _ClassVar[int]
    TEXT_LEN_FIELD_NUMBER: _ClassVar[int]
    KV_BYTES_PER_CHUNK_FIELD_NUMBER: _ClassVar[int]
    TEMPORAL_COMPRESSION_FIELD_NUMBER: _ClassVar[int]
    LATENT_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    LATENT_WIDTH_FIELD_NUMBER: _ClassVar[int]
    source: str
    family: str
    layers: int
    width: int
    heads: int
    video_steps: int
    action_steps: int
    guidance: float
    device: str
    ready: bool
    attn_window: int
    text_len: int
    kv_bytes_per_chunk: int
    temporal_compression: int
    latent_height: int
    latent_width: int
    def __init__(self, source: _Optional[str] = ..., family: _Optional[str] = ..., layers: _Optional[int] = ..., width: _Optional[int] = ..., heads: _Optional[int] = ..., video_steps: _Optional[int] = ..., action_steps: _Optional[int] = ..., guidance: _Optional[float] = ..., device: _Optional[str] = ..., ready: _Optional[bool] = ..., attn_window: _Optional[int] = ..., text_len: _Optional[int] = ..., kv_bytes_per_chunk: _Optional[int] = ..., temporal_compression: _Optional[int] = ..., latent_height: _Optional[int] = ..., latent_width: _Optional[int] = ...) -> None: ...

class ProgressInfo(_message.Message):
    __slots__ = ("executed", "imagined", "openai_base_url", "openai_model")
    EXECUTED_FIELD_NUMBER: _ClassVar[int]
    IMAGINED_FIELD_NUMBER: _ClassVar[int]
    OPENAI_BASE_URL_FIELD_NUMBER: _ClassVar[int]
    OPENAI_MODEL_FIELD_NUMBER: _ClassVar[int]
    executed: str
    imagined: str
    openai_base_url: str
    openai_model: str
    def __init__(self, executed: _Optional[str] = ..., imagined: _Optional[str] = ..., openai_base_url: _Optional[str] = ..., openai_model: _Optional[str] = ...) -> None: ...

class FareConfig(_message.Message):
    __slots__ = ("enabled", "settings")
    ENABLED_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_FIELD_NUMBER: _ClassVar[int]
    enabled: bool
    settings: FareSettings
    def __init__(self, enabled: _Optional[bool] = ..., settings: _Optional[_Union[FareSettings, _Mapping]] = ...) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("version", "cameras", "action_layout", "chunk", "model", "progress", "fare", "max_sessions", "session_idle_timeout_s", "auth_required")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    ACTION_LAYOUT_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    FARE_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    SESSION_IDLE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    AUTH_REQUIRED_FIELD_NUMBER: _ClassVar[int]
    version: str
    cameras: _containers.RepeatedCompositeFieldContainer[CameraInfo]
    action_layout: ActionLayout
    chunk: ChunkLayout
    model: ModelInfo
    progress: ProgressInfo
    fare: FareConfig
    max_sessions: int
    session_idle_timeout_s: int
    auth_required: bool
    def __init__(self, version: _Optional[str] = ..., cameras: _Optional[_Iterable[_Union[CameraInfo, _Mapping]]] = ..., action_layout: _Optional[_Union[ActionLayout, _Mapping]] = ..., chunk: _Optional[_Union[ChunkLayout, _Mapping]] = ..., model: _Optional[_Union[ModelInfo, _Mapping]] = ..., progress: _Optional[_Union[ProgressInfo, _Mapping]] = ..., fare: _Optional[_Union[FareConfig, _Mapping]] = ..., max_sessions: _Optional[int] = ..., session_idle_timeout_s: _Optional[int] = ..., auth_required: _Optional[bool] = ...) -> None: ...

class FareSettings(_message.Message):
    __slots__ = ("trigger", "prefix", "verification", "hypotheses", "score_progress", "score_visual", "score_motion", "epsilon_p", "n_s", "n_k", "tau_a", "tau_g", "r_min", "tau_v", "lambda_c", "lambda_m", "tau_m", "max_interventions", "cooldown_steps", "budget_without_trigger", "counter_policy", "peak_policy", "prefix_progress", "reset_progress", "displacement", "gripper", "reference_observations", "history_capacity", "view_downscale")
    TRIGGER_FIELD_NUMBER: _ClassVar[int]
    PREFIX_FIELD_NUMBER: _ClassVar[int]
    VERIFICATION_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    SCORE_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    SCORE_VISUAL_FIELD_NUMBER: _ClassVar[int]
    SCORE_MOTION_FIELD_NUMBER: _ClassVar[int]
    EPSILON_P_FIELD_NUMBER: _ClassVar[int]
    N_S_FIELD_NUMBER: _ClassVar[int]
    N_K_FIELD_NUMBER: _ClassVar[int]
    TAU_A_FIELD_NUMBER: _ClassVar[int]
    TAU_G_FIELD_NUMBER: _ClassVar[int]
    R_MIN_FIELD_NUMBER: _ClassVar[int]
    TAU_V_FIELD_NUMBER: _ClassVar[int]
    LAMBDA_C_FIELD_NUMBER: _ClassVar[int]
    LAMBDA_M_FIELD_NUMBER: _ClassVar[int]
    TAU_M_FIELD_NUMBER: _ClassVar[int]
    MAX_INTERVENTIONS_FIELD_NUMBER: _ClassVar[int]
    COOLDOWN_STEPS_FIELD_NUMBER: _ClassVar[int]
    BUDGET_WITHOUT_TRIGGER_FIELD_NUMBER: _ClassVar[int]
    COUNTER_POLICY_FIELD_NUMBER: _ClassVar[int]
    PEAK_POLICY_FIELD_NUMBER: _ClassVar[int]
    PREFIX_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    RESET_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    DISPLACEMENT_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    HISTORY_CAPACITY_FIELD_NUMBER: _ClassVar[int]
    VIEW_DOWNSCALE_FIELD_NUMBER: _ClassVar[int]
    trigger: bool
    prefix: bool
    verification: bool
    hypotheses: _containers.RepeatedScalarFieldContainer[Hypothesis]
    score_progress: bool
    score_visual: bool
    score_motion: bool
    epsilon_p: float
    n_s: int
    n_k: int
    tau_a: float
    tau_g: float
    r_min: int
    tau_v: float
    lambda_c: float
    lambda_m: float
    tau_m: float
    max_interventions: int
    cooldown_steps: int
    budget_without_trigger: bool
    counter_policy: CounterPolicy
    peak_policy: PeakPolicy
    prefix_progress: PrefixProgressPolicy
    reset_progress: ResetProgressPolicy
    displacement: DisplacementMeasure
    gripper: GripperMeasure
    reference_observations: int
    history_capacity: int
    view_downscale: int
    def __init__(self, trigger: _Optional[bool] = ..., prefix: _Optional[bool] = ..., verification: _Optional[bool] = ..., hypotheses: _Optional[_Iterable[_Union[Hypothesis, str]]] = ..., score_progress: _Optional[bool] = ..., score_visual: _Optional[bool] = ..., score_motion: _Optional[bool] = ..., epsilon_p: _Optional[float] = ..., n_s: _Optional[int] = ..., n_k: _Optional[int] = ..., tau_a: _Optional[float] = ..., tau_g: _Optional[float] = ..., r_min: _Optional[int] = ..., tau_v: _Optional[float] = ..., lambda_c: _Optional[float] = ..., lambda_m: _Optional[float] = ..., tau_m: _Optional[float] = ..., max_interventions: _Optional[int] = ..., cooldown_steps: _Optional[int] = ..., budget_without_trigger: _Optional[bool] = ..., counter_policy: _Optional[_Union[CounterPolicy, str]] = ..., peak_policy: _Optional[_Union[PeakPolicy, str]] = ..., prefix_progress: _Optional[_Union[PrefixProgressPolicy, str]] = ..., reset_progress: _Optional[_Union[ResetProgressPolicy, str]] = ..., displacement: _Optional[_Union[DisplacementMeasure, str]] = ..., gripper: _Optional[_Union[GripperMeasure, str]] = ..., reference_observations: _Optional[int] = ..., history_capacity: _Optional[int] = ..., view_downscale: _Optional[int] = ...) -> None: ...

class CreateSessionRequest(_message.Message):
    __slots__ = ("instruction", "seed", "goal", "fare", "fare_enabled")
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    FARE_FIELD_NUMBER: _ClassVar[int]
    FARE_ENABLED_FIELD_NUMBER: _ClassVar[int]
    instruction: str
    seed: int
    goal: Keyframe
    fare: FareSettings
    fare_enabled: bool
    def __init__(self, instruction: _Optional[str] = ..., seed: _Optional[int] = ..., goal: _Optional[_Union[Keyframe, _Mapping]] = ..., fare: _Optional[_Union[FareSettings, _Mapping]] = ..., fare_enabled: _Optional[bool] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "instruction", "seed", "next_chunk_index", "cache_chunks", "cache_bytes", "interventions", "has_goal", "fare", "idle_s", "next_keyframes", "next_action_steps")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    NEXT_CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    CACHE_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    CACHE_BYTES_FIELD_NUMBER: _ClassVar[int]
    INTERVENTIONS_FIELD_NUMBER: _ClassVar[int]
    HAS_GOAL_FIELD_NUMBER: _ClassVar[int]
    FARE_FIELD_NUMBER: _ClassVar[int]
    IDLE_S_FIELD_NUMBER: _ClassVar[int]
    NEXT_KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    NEXT_ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    instruction: str
    seed: int
    next_chunk_index: int
    cache_chunks: int
    cache_bytes: int
    interventions: int
    has_goal: bool
    fare: FareConfig
    idle_s: float
    next_keyframes: int
    next_action_steps: int
    def __init__(self, session_id: _Optional[str] = ..., instruction: _Optional[str] = ..., seed: _Optional[int] = ..., next_chunk_index: _Optional[int] = ..., cache_chunks: _Optional[int] = ..., cache_bytes: _Optional[int] = ..., interventions: _Optional[int] = ..., has_goal: _Optional[bool] = ..., fare: _Optional[_Union[FareConfig, _Mapping]] = ..., idle_s: _Optional[float] = ..., next_keyframes: _Optional[int] = ..., next_action_steps: _Optional[int] = ...) -> None: ...

class GetSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionResponse(_message.Message):
    __slots__ = ("session",)
    SESSION_FIELD_NUMBER: _ClassVar[int]
    session: SessionInfo
    def __init__(self, session: _Optional[_Union[SessionInfo, _Mapping]] = ...) -> None: ...

class StreamSessionRequest(_message.Message):
    __slots__ = ("session_id", "observation")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    observation: Observation
    def __init__(self, session_id: _Optional[str] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ...) -> None: ...

class StepRequest(_message.Message):
    __slots__ = ("session_id", "observation")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    observation: Observation
    def __init__(self, session_id: _Optional[str] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ...) -> None: ...

class ArmMotion(_message.Message):
    __slots__ = ("arm", "displacement", "gripper_variation", "blocks")
    ARM_FIELD_NUMBER: _ClassVar[int]
    DISPLACEMENT_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_VARIATION_FIELD_NUMBER: _ClassVar[int]
    BLOCKS_FIELD_NUMBER: _ClassVar[int]
    arm: str
    displacement: float
    gripper_variation: float
    blocks: bool
    def __init__(self, arm: _Optional[str] = ..., displacement: _Optional[float] = ..., gripper_variation: _Optional[float] = ..., blocks: _Optional[bool] = ...) -> None: ...

class AnchorCandidate(_message.Message):
    __slots__ = ("index", "distance", "within_threshold", "step", "progress", "status")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    WITHIN_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    index: int
    distance: float
    within_threshold: bool
    step: int
    progress: float
    status: CandidateStatus
    def __init__(self, index: _Optional[int] = ..., distance: _Optional[float] = ..., within_threshold: _Optional[bool] = ..., step: _Optional[int] = ..., progress: _Optional[float] = ..., status: _Optional[_Union[CandidateStatus, str]] = ...) -> None: ...

class HypothesisScore(_message.Message):
    __slots__ = ("hypothesis", "predicted_progress", "visual_discrepancy", "motion", "score", "kept_chunks", "progress_term", "visual_term", "motion_term")
    HYPOTHESIS_FIELD_NUMBER: _ClassVar[int]
    PREDICTED_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    VISUAL_DISCREPANCY_FIELD_NUMBER: _ClassVar[int]
    MOTION_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    KEPT_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_TERM_FIELD_NUMBER: _ClassVar[int]
    VISUAL_TERM_FIELD_NUMBER: _ClassVar[int]
    MOTION_TERM_FIELD_NUMBER: _ClassVar[int]
    hypothesis: Hypothesis
    predicted_progress: float
    visual_discrepancy: float
    motion: float
    score: float
    kept_chunks: int
    progress_term: float
    visual_term: float
    motion_term: float
    def __init__(self, hypothesis: _Optional[_Union[Hypothesis, str]] = ..., predicted_progress: _Optional[float] = ..., visual_discrepancy: _Optional[float] = ..., motion: _Optional[float] = ..., score: _Optional[float] = ..., kept_chunks: _Optional[int] = ..., progress_term: _Optional[float] = ..., visual_term: _Optional[float] = ..., motion_term: _Optional[float] = ...) -> None: ...

class ScoreTerms(_message.Message):
    __slots__ = ("progress", "visual", "motion")
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    VISUAL_FIELD_NUMBER: _ClassVar[int]
    MOTION_FIELD_NUMBER: _ClassVar[int]
    progress: TermStatus
    visual: TermStatus
    motion: TermStatus
    def __init__(self, progress: _Optional[_Union[TermStatus, str]] = ..., visual: _Optional[_Union[TermStatus, str]] = ..., motion: _Optional[_Union[TermStatus, str]] = ...) -> None: ...

class PostCommit(_message.Message):
    __slots__ = ("accumulated_progress", "peak_progress", "stagnation_steps", "peak_stall_steps", "cache_chunks", "cooldown_remaining")
    ACCUMULATED_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    PEAK_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    STAGNATION_STEPS_FIELD_NUMBER: _ClassVar[int]
    PEAK_STALL_STEPS_FIELD_NUMBER: _ClassVar[int]
    CACHE_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    COOLDOWN_REMAINING_FIELD_NUMBER: _ClassVar[int]
    accumulated_progress: float
    peak_progress: float
    stagnation_steps: int
    peak_stall_steps: int
    cache_chunks: int
    cooldown_remaining: int
    def __init__(self, accumulated_progress: _Optional[float] = ..., peak_progress: _Optional[float] = ..., stagnation_steps: _Optional[int] = ..., peak_stall_steps: _Optional[int] = ..., cache_chunks: _Optional[int] = ..., cooldown_remaining: _Optional[int] = ...) -> None: ...

class DecisionRecord(_message.Message):
    __slots__ = ("progress", "progress_backend", "accumulated_progress", "peak_progress", "stagnation_steps", "peak_stall_steps", "stagnating", "admissible", "arms", "triggered", "trigger_reason", "skip_reasons", "beta", "anchor_candidates", "anchor", "hypotheses", "choice", "interventions", "notes", "step", "cache_chunks_before", "peak_progress_before", "interventions_budget", "choice_basis", "hypotheses_requested", "score_terms", "anchor_current_position", "progress_invalid_reason", "after")
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_BACKEND_FIELD_NUMBER: _ClassVar[int]
    ACCUMULATED_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    PEAK_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    STAGNATION_STEPS_FIELD_NUMBER: _ClassVar[int]
    PEAK_STALL_STEPS_FIELD_NUMBER: _ClassVar[int]
    STAGNATING_FIELD_NUMBER: _ClassVar[int]
    ADMISSIBLE_FIELD_NUMBER: _ClassVar[int]
    ARMS_FIELD_NUMBER: _ClassVar[int]
    TRIGGERED_FIELD_NUMBER: _ClassVar[int]
    TRIGGER_REASON_FIELD_NUMBER: _ClassVar[int]
    SKIP_REASONS_FIELD_NUMBER: _ClassVar[int]
    BETA_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    CHOICE_FIELD_NUMBER: _ClassVar[int]
    INTERVENTIONS_FIELD_NUMBER: _ClassVar[int]
    NOTES_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    CACHE_CHUNKS_BEFORE_FIELD_NUMBER: _ClassVar[int]
    PEAK_PROGRESS_BEFORE_FIELD_NUMBER: _ClassVar[int]
    INTERVENTIONS_BUDGET_FIELD_NUMBER: _ClassVar[int]
    CHOICE_BASIS_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESES_REQUESTED_FIELD_NUMBER: _ClassVar[int]
    SCORE_TERMS_FIELD_NUMBER: _ClassVar[int]
    ANCHOR_CURRENT_POSITION_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_INVALID_REASON_FIELD_NUMBER: _ClassVar[int]
    AFTER_FIELD_NUMBER: _ClassVar[int]
    progress: float
    progress_backend: str
    accumulated_progress: float
    peak_progress: float
    stagnation_steps: int
    peak_stall_steps: int
    stagnating: bool
    admissible: bool
    arms: _containers.RepeatedCompositeFieldContainer[ArmMotion]
    triggered: bool
    trigger_reason: TriggerReason
    skip_reasons: _containers.RepeatedScalarFieldContainer[SkipReason]
    beta: int
    anchor_candidates: _containers.RepeatedCompositeFieldContainer[AnchorCandidate]
    anchor: int
    hypotheses: _containers.RepeatedCompositeFieldContainer[HypothesisScore]
    choice: Hypothesis
    interventions: int
    notes: _containers.RepeatedScalarFieldContainer[str]
    step: int
    cache_chunks_before: int
    peak_progress_before: float
    interventions_budget: int
    choice_basis: ChoiceBasis
    hypotheses_requested: _containers.RepeatedScalarFieldContainer[Hypothesis]
    score_terms: ScoreTerms
    anchor_current_position: int
    progress_invalid_reason: str
    after: PostCommit
    def __init__(self, progress: _Optional[float] = ..., progress_backend: _Optional[str] = ..., accumulated_progress: _Optional[float] = ..., peak_progress: _Optional[float] = ..., stagnation_steps: _Optional[int] = ..., peak_stall_steps: _Optional[int] = ..., stagnating: _Optional[bool] = ..., admissible: _Optional[bool] = ..., arms: _Optional[_Iterable[_Union[ArmMotion, _Mapping]]] = ..., triggered: _Optional[bool] = ..., trigger_reason: _Optional[_Union[TriggerReason, str]] = ..., skip_reasons: _Optional[_Iterable[_Union[SkipReason, str]]] = ..., beta: _Optional[int] = ..., anchor_candidates: _Optional[_Iterable[_Union[AnchorCandidate, _Mapping]]] = ..., anchor: _Optional[int] = ..., hypotheses: _Optional[_Iterable[_Union[HypothesisScore, _Mapping]]] = ..., choice: _Optional[_Union[Hypothesis, str]] = ..., interventions: _Optional[int] = ..., notes: _Optional[_Iterable[str]] = ..., step: _Optional[int] = ..., cache_chunks_before: _Optional[int] = ..., peak_progress_before: _Optional[float] = ..., interventions_budget: _Optional[int] = ..., choice_basis: _Optional[_Union[ChoiceBasis, str]] = ..., hypotheses_requested: _Optional[_Iterable[_Union[Hypothesis, str]]] = ..., score_terms: _Optional[_Union[ScoreTerms, _Mapping]] = ..., anchor_current_position: _Optional[int] = ..., progress_invalid_reason: _Optional[str] = ..., after: _Optional[_Union[PostCommit, _Mapping]] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("encode_ms", "model_ms", "progress_ms", "queue_ms", "total_ms")
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    MODEL_MS_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    encode_ms: float
    model_ms: float
    progress_ms: float
    queue_ms: float
    total_ms: float
    def __init__(self, encode_ms: _Optional[float] = ..., model_ms: _Optional[float] = ..., progress_ms: _Optional[float] = ..., queue_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class StepResponse(_message.Message):
    __slots__ = ("session_id", "chunk_index", "actions", "decision", "timing", "cache_chunks", "cache_bytes", "pinned_steps", "next_keyframes", "next_action_steps", "replayed")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    DECISION_FIELD_NUMBER: _ClassVar[int]
    TIMING_FIELD_NUMBER: _ClassVar[int]
    CACHE_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    CACHE_BYTES_FIELD_NUMBER: _ClassVar[int]
    PINNED_STEPS_FIELD_NUMBER: _ClassVar[int]
    NEXT_KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    NEXT_ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    REPLAYED_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    chunk_index: int
    actions: ActionChunk
    decision: DecisionRecord
    timing: Timing
    cache_chunks: int
    cache_bytes: int
    pinned_steps: int
    next_keyframes: int
    next_action_steps: int
    replayed: bool
    def __init__(self, session_id: _Optional[str] = ..., chunk_index: _Optional[int] = ..., actions: _Optional[_Union[ActionChunk, _Mapping]] = ..., decision: _Optional[_Union[DecisionRecord, _Mapping]] = ..., timing: _Optional[_Union[Timing, _Mapping]] = ..., cache_chunks: _Optional[int] = ..., cache_bytes: _Optional[int] = ..., pinned_steps: _Optional[int] = ..., next_keyframes: _Optional[int] = ..., next_action_steps: _Optional[int] = ..., replayed: _Optional[bool] = ...) -> None: ...
