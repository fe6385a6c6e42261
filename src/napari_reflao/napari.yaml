name: napari-reflao
display_name: napari-reflao
visibility: public
categories: ["Acquisition", "Image Processing"]
contributions:
  commands:
    - id: napari-reflao.microscope
      python_name: napari_reflao._widgets:MicroscopeWidget
      title: Microscope
    - id: napari-reflao.focus_stack
      python_name: napari_reflao._widgets:FocusStackWidget
      title: Focus stack
    - id: napari-reflao.slm
      python_name: napari_reflao._widgets:SLMWidget
      title: SLM
    - id: napari-reflao.dataset
      python_name: napari_reflao._widgets:DatasetWidget
      title: Dataset
    - id: napari-reflao.training
      python_name: napari_reflao._widgets:TrainingWidget
      title: Training
    - id: napari-reflao.correction
      python_name: napari_reflao._widgets:CorrectionWidget
      title: Correction
    - id: napari-reflao.calibration
      python_name: napari_reflao._widgets:CalibrationWidget
      title: Calibration
    - id: napari-reflao.sample_aberrated
      python_name: napari_reflao._widgets._sample_data:aberrated_focus_stack
      title: Simulated focus stack (aberrated)
    - id: napari-reflao.sample_unaberrated
      python_name: napari_reflao._widgets._sample_data:unaberrated_focus_stack
      title: Simulated focus stack (no aberration)
  widgets:
    - command: napari-reflao.microscope
      display_name: Microscope
    - command: napari-reflao.focus_stack
      display_name: Focus stack
    - command: napari-reflao.slm
      display_name: SLM
    - command: napari-reflao.dataset
      display_name: Dataset
    - command: napari-reflao.training
      display_name: Training
    - command: napari-reflao.correction
      display_name: Correction
    - command: napari-reflao.calibration
      display_name: Calibration
  sample_data:
    - command: napari-reflao.sample_aberrated
      key: focus_stack_aberrated
      display_name: Simulated focus stack (aberrated)
    - command: napari-reflao.sample_unaberrated
      key: focus_stack_unaberrated
      display_name: Simulated focus stack (no aberration)
