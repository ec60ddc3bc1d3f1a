"""Streaming force estimation: volumes in (recording, folder, socket), smoothed forces out.

``StreamEngine`` validates each volume, runs a fitted pipeline's features and estimator on
it, Kalman-filters the estimate with the real time step and reports latency;
``run_stream`` wires a study's pipeline, a source and a sink together (``hybridforce
stream``). Sources live in :mod:`.sources`, sinks in :mod:`.sinks`, the socket frame format
and its client :func:`send_frames` in :mod:`.protocol`.
"""

from hybridforce.stream.engine import FrameQueue, StreamEngine
from hybridforce.stream.model import PipelineModel
from hybridforce.stream.protocol import Frame, FrameError, encode_frame, send_frames
from hybridforce.stream.run import run_stream
from hybridforce.stream.sinks import CsvSink, JsonLinesSink, TcpPublisher, open_sink
from hybridforce.stream.sources import DatasetSource, FolderSource, TcpSource, open_source
from hybridforce.stream.summary import StreamSummary

__all__ = ["run_stream", "StreamEngine", "PipelineModel", "FrameQueue", "StreamSummary",
           "Frame", "FrameError", "encode_frame", "send_frames", "DatasetSource",
           "FolderSource", "TcpSource", "open_source", "JsonLinesSink", "CsvSink",
           "TcpPublisher", "open_sink"]
